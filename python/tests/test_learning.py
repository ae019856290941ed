"""A learning smoke test on hbl.make_vec: a pure-numpy tabular Q-learner on needle:two-gates
(64 sub-environments, state mode) solves the level within 12 rounds of 2,000 vector steps
(about two seconds), where the uniform random policy never does.

The table: the needle's direction of motion in 12 sectors × its height relative to the next
gate in 7 bands × its distance to the gate in 4 bands; five actions of the 51 steering bins
(full left, half left, straight, half right, full right). Updates average the TD errors of
every sub-environment that visited a (state, action) pair in the step, so 64 copies at the
same fixed start do not add up to one 64-fold step."""

import numpy as np

import hbl

N = 64
ACTIONS = np.array([0, 12, 25, 38, 50])
DIRECTIONS, HEIGHTS, DISTANCES = 12, 7, 4


def features(obs):
    # State: needle x, y (up), heading (turns), next gate x, y, angle; the needle moves
    # along 0.5 - heading turns.
    motion = (0.5 - obs[:, 2]) % 1.0
    d = np.minimum(((motion + 0.5 / DIRECTIONS) % 1.0 * DIRECTIONS).astype(np.int64), DIRECTIONS - 1)
    h = np.clip(np.round((obs[:, 1] - obs[:, 4]) / 0.04).astype(np.int64), -3, 3) + 3
    x = np.clip(((obs[:, 3] - obs[:, 0]) / 0.06).astype(np.int64), 0, DISTANCES - 1)
    return (d * HEIGHTS + h) * DISTANCES + x


def play(env, q, steps, seed, epsilon=0.0, alpha=0.3, gamma=0.97, learn=False, policy=None):
    """Plays `steps` vector steps; returns (success rate, episodes ended)."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    s = features(obs)
    resetting = np.zeros(N, bool)  # this step is an autoreset (NEXT_STEP): no transition
    ended = successes = 0
    for _ in range(steps):
        a = q[s].argmax(1) if policy is None else policy(rng)
        explore = rng.random(N) < epsilon
        a[explore] = rng.integers(0, len(ACTIONS), explore.sum())
        obs, reward, terminated, truncated, info = env.step(ACTIONS[a])
        s2 = features(obs)
        if learn:
            i = np.nonzero(~resetting)[0]
            target = reward[i] + gamma * q[s2[i]].max(1) * ~terminated[i]
            k = s[i] * len(ACTIONS) + a[i]
            td = np.bincount(k, target - q.flat[k], minlength=q.size)
            visits = np.bincount(k, minlength=q.size)
            q.flat[:] += alpha * td / np.maximum(visits, 1)
        done = terminated | truncated
        ended += int(done.sum())
        successes += int(info["success"][done].sum())
        resetting, s = done, s2
    return successes / max(ended, 1), ended


def test_tabular_q_learner_solves_two_gates():
    env = hbl.make_vec("needle:two-gates", num_envs=N)
    q = np.zeros((DIRECTIONS * HEIGHTS * DISTANCES, len(ACTIONS)))
    random_rate, random_ended = play(
        env, q, 300, seed=0, policy=lambda rng: rng.integers(0, len(ACTIONS), N)
    )
    assert random_ended > N and random_rate == 0.0, (random_rate, random_ended)
    greedy = []
    for round_ in range(12):
        play(env, q, 2000, seed=1 + round_, epsilon=0.1, learn=True)
        rate, ended = play(env, q, 300, seed=100 + round_)
        greedy.append(rate)
        if rate >= 0.9 and ended >= N:
            break
    assert max(greedy) >= 0.9, f"greedy success per round: {greedy}"
