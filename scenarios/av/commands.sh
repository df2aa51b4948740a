#!/usr/bin/env bash
# Regenerate the bundled AV networks (eclipse-sumo 1.28 wheel; run from this folder:
#   bash commands.sh). Every network here was made by exactly these commands.
set -euo pipefail
SUMO_HOME="$(python -c 'import sumo; print(sumo.SUMO_HOME)')"
export SUMO_HOME
BIN="$SUMO_HOME/bin"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

# train: 4x4 grid, 120 m blocks, priority_stop junctions with random major roads, then two
# traffic lights, one all-way stop and one right-before-left junction patched in.
"$BIN/netgenerate" --grid --grid.number 4 --grid.length 120 -j priority_stop --random-priority \
    --seed 11 -o "$TMP/train.net.xml"
cat > "$TMP/train.nod.xml" <<'XML'
<nodes>
    <node id="B1" type="traffic_light"/>
    <node id="C2" type="traffic_light"/>
    <node id="B2" type="allway_stop"/>
    <node id="C1" type="right_before_left"/>
</nodes>
XML
"$BIN/netconvert" -s "$TMP/train.net.xml" -n "$TMP/train.nod.xml" -o train.net.xml.gz

# test1: spider web, 4 arms x 3 rings, 90 m apart, all-way stops with a traffic light in the
# centre, two priority junctions on the outer ring and one priority_stop.
"$BIN/netgenerate" --spider --spider.arm-number 4 --spider.circle-number 3 --spider.space-radius 90 \
    -j allway_stop --seed 21 -o "$TMP/test1.net.xml"
cat > "$TMP/test1.nod.xml" <<'XML'
<nodes>
    <node id="A1" type="traffic_light"/>
    <node id="D1" type="priority"/>
    <node id="D3" type="priority"/>
    <node id="C2" type="priority_stop"/>
</nodes>
XML
"$BIN/netconvert" -s "$TMP/test1.net.xml" -n "$TMP/test1.nod.xml" -o test1.net.xml.gz

# test2: random network (30 growth iterations), right-before-left junctions with sidewalks and
# pedestrian crossings (more foe links per junction) and random lane numbers; then traffic
# lights at the three busiest junctions and an all-way stop patched in.
"$BIN/netgenerate" --rand --rand.iterations 30 --rand.min-distance 80 --rand.max-distance 180 \
    -j right_before_left --random-priority --random-lanenumber --sidewalks.guess --crossings.guess \
    --seed 31 -o "$TMP/test2.net.xml"
cat > "$TMP/test2.nod.xml" <<'XML'
<nodes>
    <node id="27" type="traffic_light"/>
    <node id="1" type="traffic_light"/>
    <node id="45" type="traffic_light"/>
    <node id="53" type="allway_stop"/>
</nodes>
XML
"$BIN/netconvert" -s "$TMP/test2.net.xml" -n "$TMP/test2.nod.xml" -o test2.net.xml.gz

# test3: a real OSM-derived network (Braunschweig, from the eclipse-sumo wheel's
# tools/game/bs3d/bs.net.xml), rebuilt by the current netconvert.
"$BIN/netconvert" -s "$SUMO_HOME/tools/game/bs3d/bs.net.xml" -o test3.net.xml.gz

# bottleneck: two 3x3 grids (120 m blocks, priority_stop junctions with random major roads) joined
# by one two-way road, C1-D1, whose two junctions are all-way stops: every route between the two
# halves crosses both stop signs and two four-arm (obstruction-prone) junctions. Made from a 6x3
# grid by removing the other two links between columns C and D.
"$BIN/netgenerate" --grid --grid.x-number 6 --grid.y-number 3 --grid.length 120 -j priority_stop \
    --random-priority --seed 41 -o "$TMP/bottleneck.net.xml"
cat > "$TMP/bottleneck.nod.xml" <<'XML'
<nodes>
    <node id="C1" type="allway_stop"/>
    <node id="D1" type="allway_stop"/>
</nodes>
XML
"$BIN/netconvert" -s "$TMP/bottleneck.net.xml" -n "$TMP/bottleneck.nod.xml" \
    --remove-edges.explicit C0D0,D0C0,C2D2,D2C2 -o bottleneck.net.xml.gz

# transfer-train / transfer-test: the transfer pair of issue 9. Train on a 4x4 grid whose
# junctions are all priority junctions (random major roads), so the AV never has to stop at a line;
# test on a 4x4 grid of all-way stops, where every approach ends in a stop. Whether the hard brake
# at the stop line (C2) is learned before the test then depends on exploration alone.
"$BIN/netgenerate" --grid --grid.number 4 --grid.length 120 -j priority --random-priority \
    --seed 41 -o "$TMP/transfer-train.net.xml"
"$BIN/netconvert" -s "$TMP/transfer-train.net.xml" -o transfer-train.net.xml.gz
"$BIN/netgenerate" --grid --grid.number 4 --grid.length 110 -j allway_stop --seed 42 \
    -o "$TMP/transfer-test.net.xml"
"$BIN/netconvert" -s "$TMP/transfer-test.net.xml" -o transfer-test.net.xml.gz

# transfer-lights / transfer-rbl: two more transfer pairs (issue 18): train on a 4x4 grid of
# traffic lights only and test on transfer-test (all-way stops), or train on transfer-train
# (priority junctions) and test on a 4x4 grid of right-before-left junctions, where the AV must
# yield to traffic from the right at every junction. Each trains on one regulation and tests on
# another that training never showed (the regulation is a one-hot feature of phi).
"$BIN/netgenerate" --grid --grid.number 4 --grid.length 120 -j traffic_light --seed 43 \
    -o "$TMP/transfer-lights.net.xml"
"$BIN/netconvert" -s "$TMP/transfer-lights.net.xml" -o transfer-lights.net.xml.gz
"$BIN/netgenerate" --grid --grid.number 4 --grid.length 110 -j right_before_left --seed 44 \
    -o "$TMP/transfer-rbl.net.xml"
"$BIN/netconvert" -s "$TMP/transfer-rbl.net.xml" -o transfer-rbl.net.xml.gz
# crossing: one signalised cross intersection C with four 150 m dead-end arms (the shape of
# highway-env's intersection-v0), one lane each way, 50 km/h, no U-turns, from a plain node/edge file.
cat > "$TMP/crossing.nod.xml" <<'XML'
<nodes>
    <node id="C" x="0" y="0" type="traffic_light"/>
    <node id="N" x="0" y="150" type="dead_end"/>
    <node id="E" x="150" y="0" type="dead_end"/>
    <node id="S" x="0" y="-150" type="dead_end"/>
    <node id="W" x="-150" y="0" type="dead_end"/>
</nodes>
XML
cat > "$TMP/crossing.edg.xml" <<'XML'
<edges>
    <edge id="NC" from="N" to="C" numLanes="1" speed="13.89"/>
    <edge id="CN" from="C" to="N" numLanes="1" speed="13.89"/>
    <edge id="EC" from="E" to="C" numLanes="1" speed="13.89"/>
    <edge id="CE" from="C" to="E" numLanes="1" speed="13.89"/>
    <edge id="SC" from="S" to="C" numLanes="1" speed="13.89"/>
    <edge id="CS" from="C" to="S" numLanes="1" speed="13.89"/>
    <edge id="WC" from="W" to="C" numLanes="1" speed="13.89"/>
    <edge id="CW" from="C" to="W" numLanes="1" speed="13.89"/>
</edges>
XML
"$BIN/netconvert" -n "$TMP/crossing.nod.xml" -e "$TMP/crossing.edg.xml" --no-turnarounds -o crossing.net.xml.gz

# Not bundled: the ~1000-junction benchmark network (32 x 32 grid, 1024 junctions, traffic
# lights guessed everywhere but the corners), written to /tmp:
#   "$BIN/netgenerate" --grid --grid.number 32 --grid.length 100 -j priority_stop --random-priority \
#       --tls.guess --tls.guess.threshold 0 --seed 7 -o /tmp/grid1024.net.xml
# and measured with
#   PYTHONPATH=. python -c "import time; from av_clpf.road import load_environment; \
#       from av_clpf.core.solvers import solve; t=time.perf_counter(); env=load_environment( \
#       '/tmp/grid1024.net.xml'); solve(env.mdp); print(env.mdp.num_states, time.perf_counter()-t)"
