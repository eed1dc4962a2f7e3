"""PPO's advantage estimation, one iteration's batch: ``python -m benchmarks.advantage --json``.

Times GAE over a batch of ``--num-envs`` x ``--rollout-steps`` transitions (the training default,
4,096 x 16) with the critic of a fresh actor-critic (``controllers.rl.policy``, the default config),
two ways, interleaved ``--repeats`` times:

* ``torchrl``: torchrl's GAE with the critic as its value network (the critic on the observations
  and on the next observations, 2 x T x N rows);
* ``bootstrapped``: ``controllers.rl.ppo.bootstrap_values`` (T x N + N + the done steps' rows) and
  torchrl's GAE on those values (what training runs).

One JSON line per way (with the code version and the machine, benchmarks.context): ``ms_p50``,
``ms_min``, ``critic_rows``; and ``max_abs_diff`` of the advantages of the two.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch
from tensordict import TensorDict

from benchmarks.context import with_context


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines only (the default prints them too)")
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--rollout-steps", type=int, default=16)
    parser.add_argument("--done-fraction", type=float, default=0.01, help="share of transitions that end an episode")
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args(argv)

    from torchrl.objectives.value import GAE

    from controllers.rl.config import PolicyConfig
    from controllers.rl.policy import ActorCritic
    from controllers.rl.ppo import bootstrap_values

    steps, n, dim = args.rollout_steps, args.num_envs, 43
    generator = torch.Generator().manual_seed(0)
    model = ActorCritic(dim, PolicyConfig())
    obs = torch.randn(steps, n, dim, generator=generator)
    next_obs = torch.cat((obs[1:], torch.randn(1, n, dim, generator=generator)))
    done = torch.rand(steps, n, generator=generator) < args.done_fraction
    next_obs[done] = torch.randn(int(done.sum()), dim, generator=generator)  # a reset: the next obs is the terminal one
    reward = torch.randn(steps, n, 1, generator=generator)

    def batch(**values: dict) -> TensorDict:
        return TensorDict(observation=obs, **values.get("now", {}),
                          next=TensorDict(observation=next_obs, reward=reward, done=done[..., None], terminated=done[..., None],
                                          **values.get("next", {}), batch_size=[steps, n]),
                          batch_size=[steps, n]).transpose(0, 1)

    plain = GAE(gamma=0.99, lmbda=0.95, value_network=model.critic, average_gae=False)
    given = GAE(gamma=0.99, lmbda=0.95, value_network=None, average_gae=False)

    def torchrl_way() -> torch.Tensor:
        return plain(batch())["advantage"]

    def bootstrapped_way() -> torch.Tensor:
        value, next_value = bootstrap_values(model.critic, obs, next_obs, done)
        return given(batch(now={"state_value": value}, next={"state_value": next_value}))["advantage"]

    ways = {"torchrl": (torchrl_way, 2 * steps * n), "bootstrapped": (bootstrapped_way, steps * n + n + int(done[:-1].sum()))}
    times: dict[str, list[float]] = {name: [] for name in ways}
    with torch.no_grad():
        diff = float((torchrl_way() - bootstrapped_way()).abs().max())
        for _ in range(args.repeats):
            for name, (fn, _rows) in ways.items():
                started = time.perf_counter()
                fn()
                times[name].append((time.perf_counter() - started) * 1e3)
    for name, (_fn, rows) in ways.items():
        line = {"benchmark": "advantage", "way": name, "num_envs": n, "rollout_steps": steps, "critic_rows": rows,
                "repeats": args.repeats, "threads": torch.get_num_threads(), "ms_p50": round(float(np.median(times[name])), 1),
                "ms_min": round(min(times[name]), 1), "max_abs_diff": diff}
        print(json.dumps(with_context(line)), file=sys.stdout, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
