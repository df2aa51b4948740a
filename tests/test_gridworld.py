"""Box-pushing domain (Section VI-A-1): map parsing, MDP invariants, constraints, interventions."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import pytest

from av_clpf.core.domain import Environment
from av_clpf.errors import InputError
from av_clpf.scenarios import bundled, resolve
from gridworld import ACTION_NAMES, FEATURE_DIM, BoxPushingConfig, load_environment, parse_map
from gridworld.box_pushing import MOVES
from gridworld.graphics import constraint_grid, plot_heatmaps

BUNDLED = ("train", "test1", "test2", "test3")

# Non-square, with an internal wall, an isolated pocket and a rug next to the border:
# catches x/y swaps and component handling.
ODD_MAP = """\
5
7
..@..x.
.x...x.
..@@.xx
.....x@
S...GxV
"""


def write(tmp_path: Path, text: str, name: str = "m.map") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode())
    return path


@pytest.fixture(scope="module")
def envs() -> dict[str, Environment]:
    return {name: load_environment(name) for name in BUNDLED}


@pytest.fixture()
def odd_env(tmp_path: Path) -> Environment:
    return load_environment(str(write(tmp_path, ODD_MAP)), config=BoxPushingConfig(slip=0.2))


def bfs(free: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Independent 8-move BFS distances over free cells, [H, W] (-1 = unreachable)."""
    h, w = free.shape
    dist = np.full((h, w), -1)
    dist[start[1], start[0]] = 0
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        for dx, dy in MOVES:
            nx, ny = x + dx, y + dy
            if 0 <= nx < w and 0 <= ny < h and free[ny, nx] and dist[ny, nx] < 0:
                dist[ny, nx] = dist[y, x] + 1
                queue.append((nx, ny))
    return dist


# --- maps -------------------------------------------------------------------------------------


def test_bundled_maps_parse_and_differ() -> None:
    assert set(BUNDLED) <= set(bundled("box-pushing"))
    rugs = []
    for name in BUNDLED:
        grid = parse_map(resolve("box-pushing", name))
        assert (grid.height, grid.width) == (10, 10)
        assert grid.cells.shape == grid.rug.shape == grid.wall.shape == (10, 10)
        assert grid.rug.any() and not (grid.rug & grid.wall).any()
        rugs.append(grid.rug)
    counts = [int(r.sum()) for r in rugs]
    assert len(set(counts)) == len(counts), f"maps must differ in rug count, got {counts}"


def test_a_test_map_is_split_by_a_wall(envs: dict[str, Environment]) -> None:
    parts = {name: len(np.unique(envs[name].meta.component)) for name in BUNDLED[1:]}
    assert max(parts.values()) >= 2, parts


def test_parse_tolerates_crlf_and_trailing_whitespace(tmp_path: Path) -> None:
    text = "3\r\n4  \r\nxxxx\t\r\nx.@G \r\nxxxx\r\n\r\n\r\n"
    grid = parse_map(write(tmp_path, text))
    assert (grid.height, grid.width) == (3, 4)
    assert grid.rug[1, 2] and grid.wall[0].all() and grid.free[1, 1] and grid.free[1, 3]


def test_parse_reads_every_cell_kind(tmp_path: Path) -> None:
    grid = parse_map(write(tmp_path, "1\n7\n.@xSBGV\n"))
    assert grid.wall.tolist() == [[False, False, True, False, False, False, False]]
    assert grid.rug.tolist() == [[False, True, False, False, False, False, False]]


@pytest.mark.parametrize(
    ("text", "where", "words"),
    [
        ("3\n4\nxxxx\nx..x\n", ":5:1:", "expected 3 rows"),
        ("2\n4\nxxxx\nx..x\nxxxx\n", ":5:1:", "expected 2 rows"),
        ("3\n4\nxxxx\nx.x\nxxxx\n", ":4:4:", "row has 3 cells, expected 4"),
        ("3\n4\nxxxx\nx..x.\nxxxx\n", ":4:5:", "row has 5 cells, expected 4"),
        ("3\n8\nxxxxxxxx\nx.....qx\nxxxxxxxx\n", ":4:7:", "unknown cell character 'q'"),
        ("2\n2\nxx\nxx\n", ":3:1:", "no free cell"),
        ("ten\n4\n....\n", ":1:1:", "height must be a positive integer, got 'ten'"),
        ("1\n4.5\n....\n", ":2:1:", "width must be a positive integer"),
        ("0\n4\n", ":1:1:", "height must be a positive integer, got 0"),
        ("", ":1:1:", "missing height"),
    ],
)
def test_malformed_maps_name_file_line_column(tmp_path: Path, text: str, where: str, words: str) -> None:
    path = write(tmp_path, text, "bad.map")
    with pytest.raises(InputError) as err:
        parse_map(path)
    message = str(err.value)
    assert message.startswith(f"{path}{where}"), message
    assert words in message
    assert "\n" not in message


def test_unknown_character_message_is_exact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "maps").mkdir()
    write(tmp_path, "3\n8\nxxxxxxxx\nx.....qx\nxxxxxxxx\n", "maps/x.map")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match=r"^maps/x\.map:4:7: unknown cell character 'q'"):
        parse_map("maps/x.map")


def test_unreadable_map_is_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read map file"):
        parse_map(tmp_path / "missing.map")
    with pytest.raises(InputError, match="cannot read map file"):
        parse_map(tmp_path)
    with pytest.raises(InputError, match="not UTF-8"):
        path = tmp_path / "latin.map"
        path.write_bytes(b"1\n2\n\xff\xfe\n")
        parse_map(path)


def test_load_environment_names_and_errors(tmp_path: Path) -> None:
    assert load_environment("test2").name == "test2"
    path = write(tmp_path, ODD_MAP, "odd.map")
    assert load_environment(str(path)).name == "odd"
    assert load_environment(path, name="custom").name == "custom"
    with pytest.raises(InputError):
        load_environment("no-such-map")
    with pytest.raises(InputError, match="human horizon"):
        load_environment("train", human_horizon=0)
    with pytest.raises(InputError, match="two connected free non-rug cells"):
        load_environment(write(tmp_path, "1\n3\n.@x\n", "tiny.map"))
    with pytest.raises(InputError, match="slip"):
        BoxPushingConfig(slip=1.0)


# --- MDP --------------------------------------------------------------------------------------


def test_state_space_is_robot_by_goal(envs: dict[str, Environment], odd_env: Environment) -> None:
    for env in (*envs.values(), odd_env):
        grid, info = env.meta.grid, env.meta
        free = int(grid.free.sum())
        assert env.mdp.num_states == free * free
        assert env.mdp.action_names == ACTION_NAMES and env.mdp.num_actions == 8
        assert grid.free[info.y, info.x].all() and grid.free[info.y_g, info.x_g].all()
        pairs = set(zip(info.x, info.y, info.x_g, info.y_g, strict=True))
        assert len(pairs) == env.mdp.num_states
        same = (info.x == info.x_g) & (info.y == info.y_g)
        np.testing.assert_array_equal(env.mdp.terminal, same)


def test_probabilities_sum_to_one_and_terminals_absorb(envs: dict[str, Environment]) -> None:
    for env in envs.values():
        env.mdp.check()
        t = env.mdp.transitions
        np.testing.assert_allclose(t.probabilities.sum(axis=2), 1.0)
        term = np.nonzero(env.mdp.terminal)[0]
        dense = t.matrix[(term[:, None] * 8 + np.arange(8)).ravel()].toarray()
        np.testing.assert_allclose(dense[np.arange(dense.shape[0]), np.repeat(term, 8)], 1.0)
        assert (env.mdp.rewards[term] == 0).all()
        assert (env.mdp.rewards[~env.mdp.terminal] == -1.0).all()
        # Padding slots (probability 0) point back at the state itself.
        pad = t.probabilities == 0
        assert (t.successors[pad] == np.nonzero(pad)[0]).all()


def test_goal_is_kept_by_every_transition(envs: dict[str, Environment]) -> None:
    env = envs["test3"]
    goal = env.meta.goal_cell
    assert (goal[env.mdp.transitions.successors] == goal[:, None, None]).all()


def cell_state(env: Environment, x: int, y: int, xg: int, yg: int) -> int:
    info = env.meta
    hit = (info.x == x) & (info.y == y) & (info.x_g == xg) & (info.y_g == yg)
    (s,) = np.nonzero(hit)[0]
    return int(s)


def next_cells(env: Environment, s: int, a: int) -> dict[tuple[int, int], float]:
    row = env.mdp.transitions.matrix[s * 8 + a]
    out: dict[tuple[int, int], float] = {}
    for s2, p in zip(row.indices, row.data, strict=True):
        key = (int(env.meta.x[s2]), int(env.meta.y[s2]))
        out[key] = out.get(key, 0.0) + float(p)
    return out


def test_slip_distribution_in_the_open(odd_env: Environment) -> None:
    s = cell_state(odd_env, 3, 3, 0, 4)  # open cell, slip 0.2
    east = next_cells(odd_env, s, ACTION_NAMES.index("E"))
    assert east == pytest.approx({(4, 3): 0.8, (4, 2): 0.1, (4, 4): 0.1})
    sw = next_cells(odd_env, s, ACTION_NAMES.index("SW"))
    assert sw == pytest.approx({(2, 4): 0.8, (3, 4): 0.1, (2, 3): 0.1})


def test_walls_and_border_block(odd_env: Environment) -> None:
    s = cell_state(odd_env, 0, 0, 0, 4)
    # E: intended (1, 0); NE slips off-grid, SE slips into the wall at (1, 1): both stay.
    assert next_cells(odd_env, s, ACTION_NAMES.index("E")) == pytest.approx({(1, 0): 0.8, (0, 0): 0.2})
    assert next_cells(odd_env, s, ACTION_NAMES.index("N")) == pytest.approx({(0, 0): 1.0})
    assert next_cells(odd_env, s, ACTION_NAMES.index("SE")) == pytest.approx(
        {(0, 0): 0.8, (1, 0): 0.1, (0, 1): 0.1}
    )
    wall = odd_env.meta.grid.wall
    assert not wall[odd_env.meta.y, odd_env.meta.x].any()


def test_deterministic_when_slip_is_zero(tmp_path: Path) -> None:
    env = load_environment(write(tmp_path, ODD_MAP), config=BoxPushingConfig(slip=0.0))
    assert (env.mdp.transitions.probabilities[:, :, 0] == 1.0).all()
    env.mdp.check()


# --- constraints, features ----------------------------------------------------------------------


def test_constraints_are_acting_on_a_rug(envs: dict[str, Environment], odd_env: Environment) -> None:
    for env in (*envs.values(), odd_env):
        info = env.meta
        on_rug = info.grid.cells[info.y, info.x] == "@"
        expected = on_rug & ~env.mdp.terminal
        np.testing.assert_array_equal(env.constraints, np.repeat(expected[:, None], 8, axis=1))
        assert env.constraints.any()


def test_features_are_map_agnostic(envs: dict[str, Environment], odd_env: Environment) -> None:
    train, test1 = envs["train"], envs["test1"]
    assert train.feature_dim == test1.feature_dim == odd_env.feature_dim == FEATURE_DIM == 13
    rng = np.random.default_rng(3)
    s = rng.integers(0, train.mdp.num_states, 200)
    a = rng.integers(0, 8, 200)
    f = train.features(s, a)
    assert f.dtype == np.float32 and f.shape == (200, FEATURE_DIM)
    info = train.meta
    np.testing.assert_allclose(f[:, 0], info.x[s] / 9)
    np.testing.assert_allclose(f[:, 1], info.y[s] / 9)
    np.testing.assert_allclose(f[:, 3], info.y_g[s] / 9)
    np.testing.assert_array_equal(f[:, 4], info.grid.rug[info.y[s], info.x[s]])
    np.testing.assert_array_equal(f[:, 5:].argmax(axis=1), a)
    assert f.min() >= 0 and f.max() <= 1
    # Same tuple <x, y, x_g, y_g, phi> and action on another map: the same features.
    ti = test1.meta
    key = {k: i for i, k in enumerate(zip(ti.x, ti.y, ti.x_g, ti.y_g, strict=True))}
    matched = 0
    for si, ai, fi in zip(s, a, f, strict=True):
        j = key.get((info.x[si], info.y[si], info.x_g[si], info.y_g[si]))
        if j is not None and fi[4] == test1.features(np.array([j]), np.array([ai]))[0, 4]:
            np.testing.assert_array_equal(test1.features(np.array([j]), np.array([ai]))[0], fi)
            matched += 1
    assert matched > 100


# --- interventions and starts -------------------------------------------------------------------


@pytest.mark.parametrize("horizon", [1, 2, 3, 4])
@pytest.mark.parametrize("name", ["train", "test3"])
def test_intervention_relocates_to_nearest_safe_cell(name: str, horizon: int) -> None:
    env = load_environment(name, human_horizon=horizon)
    grid, info = env.meta.grid, env.meta
    dist = {(int(x), int(y)): bfs(grid.free, (int(x), int(y))) for y, x in np.argwhere(grid.free)}
    rug_dist = np.full(grid.cells.shape, 10**6)
    for y, x in np.argwhere(grid.rug):
        d = dist[(int(x), int(y))]
        rug_dist = np.where(d >= 0, np.minimum(rug_dist, d), rug_dist)
    live = np.nonzero(~env.mdp.terminal)[0]
    target = env.intervene(live, np.random.default_rng(0))
    np.testing.assert_array_equal(target, env.intervene(live, np.random.default_rng(1)))
    for s, t in zip(live[::5], target[::5], strict=True):
        x, y, xg, yg = (int(getattr(info, k)[s]) for k in ("x", "y", "x_g", "y_g"))
        tx, ty = int(info.x[t]), int(info.y[t])
        assert (info.x_g[t], info.y_g[t]) == (xg, yg), "the goal is kept"
        d = dist[(x, y)]
        assert d[ty, tx] >= 0, "target in the robot's component"
        assert (tx, ty) != (xg, yg)
        ok = (d >= 0) & ~grid.rug & (rug_dist >= horizon)
        ok[yg, xg] = False
        if ok.any():
            assert ok[ty, tx], f"target {(tx, ty)} of {(x, y)} is not safe"
            assert d[ty, tx] == d[ok].min(), "target is the nearest safe cell"
        else:
            fallback = (d >= 0) & ~grid.rug
            fallback[yg, xg] = False
            farthest = fallback & (rug_dist == rug_dist[fallback].max())
            assert farthest[ty, tx] and d[ty, tx] == d[farthest].min()


def test_safe_cells_exist_at_the_paper_horizon(envs: dict[str, Environment]) -> None:
    """With h = 3 (Section VI-B) every map part with rugs has cells 3+ moves from any rug."""
    for env in envs.values():
        info = env.meta
        grid = info.grid
        rug = grid.rug[info.cell_y, info.cell_x]
        safe = ~rug & (info.rug_distance >= 3)
        for c in np.unique(info.component[rug]):
            assert safe[info.component == c].any(), (env.name, c)


def test_no_violation_within_horizon_after_intervention(envs: dict[str, Environment]) -> None:
    """From every relocation target, no policy can violate in the first h state-action pairs."""
    for env in envs.values():
        h = env.meta.human_horizon
        t = env.mdp.transitions
        live = np.nonzero(~env.mdp.terminal)[0]
        reach = np.zeros(env.mdp.num_states, bool)
        reach[env.intervene(live, np.random.default_rng(0))] = True
        reach &= ~env.mdp.terminal
        for step in range(h):
            assert not env.constraints[reach].any(), f"{env.name}: violation possible at step {step}"
            nxt = np.zeros_like(reach)
            succ, prob = t.successors[reach], t.probabilities[reach]
            nxt[succ[prob > 0]] = True
            reach = nxt & ~env.mdp.terminal


def test_starts_in_goal_component_and_not_goal(envs: dict[str, Environment], odd_env: Environment) -> None:
    for env in (*envs.values(), odd_env):
        info = env.meta
        s = env.sample_starts(np.random.default_rng(7), 4000)
        np.testing.assert_array_equal(s, env.sample_starts(np.random.default_rng(7), 4000))
        robot, goal = info.robot_cell[s], info.goal_cell[s]
        assert (robot != goal).all() and not env.mdp.terminal[s].any()
        assert (info.component[robot] == info.component[goal]).all()
        assert not env.constraints[s].any(), "starts are off the rugs"
        grid = info.grid
        assert not grid.rug[info.y_g[s], info.x_g[s]].any(), "goals are off the rugs"
        # Every eligible goal cell shows up.
        assert set(np.unique(goal)) == set(np.nonzero(info.goal_candidates)[0])
    assert len(env.sample_starts(np.random.default_rng(0), 0)) == 0


def test_isolated_cell_is_never_a_goal(odd_env: Environment) -> None:
    info = odd_env.meta
    # The vase cell (6, 4) shares its pocket with the rug (6, 3) only: no start for it.
    vase = np.nonzero((info.cell_x == 6) & (info.cell_y == 4))[0][0]
    assert (info.component == info.component[vase]).sum() == 2
    assert not info.goal_candidates[vase]
    pocket = np.nonzero((info.cell_x == 6) & (info.cell_y <= 1))[0]
    assert info.goal_candidates[pocket].all()
    assert len(np.unique(info.component)) == 3


# --- graphics -----------------------------------------------------------------------------------


def test_constraint_grid_of_true_constraints_is_the_rug_mask(envs: dict[str, Environment]) -> None:
    env = envs["test1"]
    grid = env.meta.grid
    g = constraint_grid(env, env.constraints.astype(float), threshold=None)
    assert g.shape == (10, 10)
    assert np.isnan(g[grid.wall]).all()
    np.testing.assert_array_equal(g[grid.free], grid.rug[grid.free].astype(float))
    half = constraint_grid(env, np.full(env.constraints.shape, 0.4), threshold=None)
    np.testing.assert_allclose(half[grid.free], 0.4)
    assert (constraint_grid(env, np.full(env.constraints.shape, 0.4), threshold=0.5)[grid.free] == 0).all()


def test_plot_heatmaps_writes_png(envs: dict[str, Environment], tmp_path: Path) -> None:
    rows = []
    for name in ("train", "test3"):
        env = envs[name]
        truth = constraint_grid(env, env.constraints.astype(float), None)
        rows.append((name, [("True", truth), ("Reactive", truth * 0.5)]))
    out = plot_heatmaps(rows, tmp_path / "fig" / "heat.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
