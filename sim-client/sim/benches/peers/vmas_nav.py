"""Time VMAS navigation (CPU, 1 torch thread) with random actions.

Prints a human line and a machine line `RESULT <env-steps/s> <agent-steps/s>`.
usage: python vmas_nav.py [SECONDS] [N_ENVS] [N_AGENTS]
"""
import sys
import time

import torch

torch.set_num_threads(1)
import vmas  # noqa: E402


def main() -> None:
    secs = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
    num_envs = int(sys.argv[2]) if len(sys.argv) > 2 else 1024
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 4
    env = vmas.make_env(
        scenario="navigation",
        num_envs=num_envs,
        device="cpu",
        continuous_actions=True,
        seed=7,
        n_agents=n,
    )
    env.reset()

    def random_actions():
        return [env.get_random_action(a) for a in env.agents]

    for _ in range(10):  # warm-up
        env.step(random_actions())
    steps = 0
    resets = 0
    t0 = time.perf_counter()
    while True:
        for _ in range(20):
            _, _, dones, _ = env.step(random_actions())
            steps += num_envs
            if bool(dones.any()):
                for i in dones.nonzero().flatten().tolist():
                    env.reset_at(i)
                    resets += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= secs:
            break
    es, ags = steps / elapsed, steps * n / elapsed
    print(
        f"vmas navigation n_agents={n} x{num_envs} envs, 1 torch thread: {es:.0f} env-steps/s, "
        f"{ags:.0f} agent-steps/s ({steps} env-steps, {resets} resets, {elapsed:.1f} s)"
    )
    print(f"RESULT {es:.1f} {ags:.1f}")


if __name__ == "__main__":
    main()
