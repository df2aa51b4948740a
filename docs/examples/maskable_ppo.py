"""Train sb3-contrib's MaskablePPO on an av-clpf env through ``action_masks()``, then evaluate it.

    pip install -e ".[test]"     # sb3-contrib, with torch 2.13.0 (CPU) installed first
    python docs/examples/maskable_ppo.py --env av_clpf/BoxPushing-v0 --steps 100000
    python docs/examples/maskable_ppo.py --env av_clpf/SumoIntersection-v0 --steps 2048 --episodes 3

The env observes the paper's state tuple (``observation="tuple"``, a ``MultiDiscrete`` space that
the MLP policy one-hot encodes). MaskablePPO asks the env for ``action_masks()`` at every step,
so it only ever samples valid actions. An evaluation episode succeeds when it ends at the goal:
``terminated`` without a collision (the AV env also terminates on a collision).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from sb3_contrib import MaskablePPO

import av_clpf  # noqa: F401  (registers the av_clpf/ ids)


def evaluate(model: MaskablePPO, env: gym.Env, episodes: int, seed: int) -> tuple[float, float]:
    """(share of episodes that reach the goal, mean steps per episode) of the greedy policy."""
    reached, steps = 0, 0
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        done = False
        while not done:
            mask = env.unwrapped.action_masks()
            action, _ = model.predict(obs, action_masks=mask, deterministic=True)
            obs, _, terminated, truncated, info = env.step(int(action))
            steps += 1
            done = terminated or truncated
        reached += int(terminated and not info.get("collision", False))
    return reached / episodes, steps / episodes


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="av_clpf/BoxPushing-v0", help="a registered av_clpf id")
    p.add_argument("--steps", type=int, default=100_000, help="training budget [env steps]")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    p.add_argument("--seed", type=int, default=0, help="seed of training and evaluation")
    p.add_argument("--n-steps", type=int, default=2048, help="PPO rollout length per update [steps]")
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # one thread: the same numbers for the same seed
    env = gym.make(args.env, observation="tuple")
    model = MaskablePPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=64, seed=args.seed, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    seconds = time.perf_counter() - t0
    eval_env = gym.make(args.env, observation="tuple")
    success, steps = evaluate(model, eval_env, args.episodes, 10_000 + args.seed)
    print(
        f"{args.env}: MaskablePPO trained {model.num_timesteps} steps in {seconds:.0f} s; reached the goal "
        f"in {success:.0%} of {args.episodes} evaluation episodes ({steps:.1f} steps per episode)"
    )
    return {"success": success, "steps": steps, "timesteps": int(model.num_timesteps)}


if __name__ == "__main__":
    main()
