"""Time PettingZoo waterworld_v4 (SISL) with random actions through the parallel API.

Prints a human line and a machine line `RESULT <env-steps/s> <agent-steps/s>`.
usage: python waterworld.py [SECONDS] [N_PURSUERS]
"""
import sys
import time

from pettingzoo.sisl import waterworld_v4


def main() -> None:
    secs = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    env = waterworld_v4.parallel_env(n_pursuers=n, render_mode=None)
    env.reset(seed=7)
    for a in env.possible_agents:
        env.action_space(a).seed(7)
    # Warm-up: one short stretch outside the timed window.
    for _ in range(50):
        env.step({a: env.action_space(a).sample() for a in env.agents})
    env.reset(seed=8)

    steps = agent_steps = episodes = 0
    t0 = time.perf_counter()
    while True:
        for _ in range(100):
            actions = {a: env.action_space(a).sample() for a in env.agents}
            env.step(actions)
            steps += 1
            agent_steps += len(actions)
            if not env.agents:
                episodes += 1
                env.reset(seed=8 + episodes)
        elapsed = time.perf_counter() - t0
        if elapsed >= secs:
            break
    env.close()
    es, ags = steps / elapsed, agent_steps / elapsed
    print(
        f"waterworld_v4 n_pursuers={n}: {es:.0f} env-steps/s, {ags:.0f} agent-steps/s "
        f"({steps} steps, {episodes} episodes, {elapsed:.1f} s)"
    )
    print(f"RESULT {es:.1f} {ags:.1f}")


if __name__ == "__main__":
    main()
