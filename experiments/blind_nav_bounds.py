"""What a policy that cannot see the goal can reach in ``blind_nav``, and what a random walk gets:
``python -m experiments.blind_nav_bounds --grid_size=7 --episode_length=40``.

The rules (envs_mjx/tasks/blind_nav.py, docs/tasks.md §6.3): the start cell s and the goal g are
uniform over distinct cells of an n × n grid (C = n² cells); an action moves one cell (a move
off the grid is no move); reaching g ends the episode with reward 1, and the episode is cut
after T actions, so success means visiting g at one of the steps 1..T. The target stream o⁻ is
the agent's own cell only.

**The blind optimum.** Until the goal is found, what a target policy sees (its cells, reward 0,
no termination) depends only on s and its own actions, never on g: the dynamics are
deterministic. So any policy, with any memory and any randomness, given s, draws a walk of T
actions from a distribution that does not depend on g, and it succeeds for goal g exactly when
the walk visits g. Its success rate from s is therefore

    (1 / (C − 1)) · Σ_{g ≠ s} P(walk visits g) = E[new cells visited] / (C − 1)
                                                ≤ max over walks of (new cells) / (C − 1),

and a deterministic open-loop walk reaches the maximum. The blind optimum is the mean over s of
max_walk |cells visited by a T-step walk from s, s excluded| / (C − 1). It is at most
min(T, C − 1) / (C − 1) (each step visits at most one new cell), with equality from s when a
simple path of min(T, C − 1) edges starts at s.

- :func:`exact_blind_optimum` searches every walk (over (cell, visited set) states): exact, for
  grids of up to 16 cells.
- :func:`blind_optimum` gives the bound min(T, C − 1)/(C − 1) and, per start, the longest simple
  path it finds of up to that many edges (depth-first, fewest onward moves first): the
  witnesses' success is a lower bound, and where it equals the upper one the optimum is exact.
- :func:`open_loop_success` plays those witness walks in the env itself over every
  (start, goal) pair: the success a real policy gets, which must equal the lower bound.

**The random walk** (uniform actions): :func:`random_walk_success` is exact (for each goal, the
probability of hitting it within T steps of the Markov chain that moves as the env does, from
matrix powers); :func:`random_walk_monte_carlo` plays uniform actions in the env wrapped as
training wraps it (EpisodeWrapper: its time limit and score).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np

from envs_mjx.tasks.blind_nav import MOVES

_MOVES = np.asarray(MOVES)


def step_cells(cell: int, grid_size: int) -> list[int]:
    """The cell after each of the four actions (a move off the grid stays put), as flat
    indices x + n·y, in the env's action order."""
    x, y = cell % grid_size, cell // grid_size
    out = []
    for dx, dy in _MOVES:
        nx = min(max(x + dx, 0), grid_size - 1)
        ny = min(max(y + dy, 0), grid_size - 1)
        out.append(int(nx + grid_size * ny))
    return out


def _check(grid_size: int, episode_length: int) -> None:
    if grid_size < 2 or episode_length < 1:
        raise ValueError(f"need grid_size >= 2 and episode_length >= 1, got {grid_size}, "
                         f"{episode_length}")


def exact_blind_optimum(grid_size: int, episode_length: int) -> float:
    """The best success rate of any policy that does not see the goal, by exhaustive search
    over every walk of ``episode_length`` actions from every start (grids of <= 16 cells)."""
    _check(grid_size, episode_length)
    cells = grid_size * grid_size
    if cells > 16:
        raise ValueError(f"exhaustive search is for grids of <= 16 cells, got {cells}")
    total = 0
    for start in range(cells):
        frontier = {(start, 1 << start)}
        for _ in range(episode_length):
            frontier = {(nxt, mask | (1 << nxt)) for cell, mask in frontier
                        for nxt in step_cells(cell, grid_size)}
        total += max(bin(mask).count("1") for _, mask in frontier) - 1
    return total / (cells * (cells - 1))


def longest_simple_path(grid_size: int, start: int, length: int,
                        max_nodes: int = 200_000) -> list[int]:
    """A simple path of up to ``length`` edges from ``start`` (the cells after ``start``):
    depth-first with the fewest-onward-moves-first order; the longest one found within
    ``max_nodes`` expansions (``length`` edges whenever it finds one)."""
    best: list[int] = []
    path: list[int] = []
    visited = {start}
    nodes = 0

    def onward(cell):
        return [c for c in set(step_cells(cell, grid_size)) if c not in visited]

    def search(cell) -> bool:
        nonlocal best, nodes
        nodes += 1
        if len(path) > len(best):
            best = list(path)
        if len(path) == length:
            return True
        if nodes > max_nodes:
            return False
        options = onward(cell)
        options.sort(key=lambda c: (len([d for d in set(step_cells(c, grid_size))
                                          if d not in visited and d != c]), c))
        for nxt in options:
            visited.add(nxt)
            path.append(nxt)
            if search(nxt):
                return True
            path.pop()
            visited.discard(nxt)
        return False

    search(start)
    return best


def actions_of(start: int, cells: list[int], grid_size: int) -> list[int]:
    """The action indices that walk from ``start`` through ``cells``."""
    out, here = [], start
    for nxt in cells:
        out.append(step_cells(here, grid_size).index(nxt))
        here = nxt
    return out


@dataclasses.dataclass
class BlindBound:
    grid_size: int
    episode_length: int
    lower: float  # the success of the witness walks
    upper: float  # min(T, C - 1) / (C - 1)
    paths: list[list[int]]  # per start cell, the witness walk's cells after the start

    @property
    def exact(self) -> bool:
        return abs(self.upper - self.lower) < 1e-12


def blind_optimum(grid_size: int, episode_length: int) -> BlindBound:
    """The bound min(T, C − 1)/(C − 1) and witness walks (simple paths) that reach a lower
    bound; the blind optimum lies in [lower, upper] and is exact where they meet."""
    _check(grid_size, episode_length)
    cells = grid_size * grid_size
    target = min(episode_length, cells - 1)
    paths = [longest_simple_path(grid_size, s, target) for s in range(cells)]
    lower = sum(len(p) for p in paths) / (cells * (cells - 1))
    return BlindBound(grid_size, episode_length, lower, target / (cells - 1), paths)


def _transition(grid_size: int) -> np.ndarray:
    cells = grid_size * grid_size
    p = np.zeros((cells, cells))
    for c in range(cells):
        for nxt in step_cells(c, grid_size):
            p[c, nxt] += 0.25
    return p


def random_walk_success(grid_size: int, episode_length: int) -> float:
    """The exact success rate of uniformly random actions: for each goal, the chance that the
    chain (goal absorbing) is at the goal after T steps, averaged over distinct (start, goal)."""
    _check(grid_size, episode_length)
    cells = grid_size * grid_size
    base = _transition(grid_size)
    total = 0.0
    for goal in range(cells):
        p = base.copy()
        p[goal] = 0.0
        p[goal, goal] = 1.0
        hit = np.linalg.matrix_power(p, episode_length)[:, goal]
        total += hit.sum() - hit[goal]
    return total / (cells * (cells - 1))


def _env(grid_size: int, episode_length: int):
    from envs_mjx import make
    return make("blind_nav", grid_size=grid_size, episode_length=episode_length)


def open_loop_success(grid_size: int, episode_length: int, paths: list[list[int]]) -> float:
    """The success of playing the walk ``paths[start]`` in the env (padded to T actions by
    repeating its last one), over every (start, goal) pair of distinct cells: exact."""
    import jax
    import jax.numpy as jnp

    env = _env(grid_size, episode_length)
    cells = grid_size * grid_size
    table = np.zeros((cells, episode_length), np.int32)
    for start, path in enumerate(paths):
        acts = actions_of(start, path, grid_size) or [0]
        acts = acts + [acts[-1]] * (episode_length - len(acts))
        table[start] = acts[:episode_length]
    starts, goals = np.array([(s, g) for s in range(cells) for g in range(cells) if s != g]).T

    def one(start, goal):
        state = env.reset_to(jnp.stack([start % grid_size, start // grid_size]),
                             jnp.stack([goal % grid_size, goal // grid_size]))

        def body(carry, action):
            state, reached = carry
            state = env.step(state, jax.nn.one_hot(action, 4))
            return (state, reached | (state.reward > 0)), None

        (_, reached), _ = jax.lax.scan(body, (state, jnp.zeros((), bool)),
                                       jnp.asarray(table)[start])
        return reached

    reached = jax.jit(jax.vmap(one))(jnp.asarray(starts), jnp.asarray(goals))
    return float(np.mean(np.asarray(reached)))


def random_walk_monte_carlo(grid_size: int, episode_length: int, episodes: int = 100_000,
                            seed: int = 0) -> tuple[float, float]:
    """(success rate, standard error) of uniform random actions in the env under its
    EpisodeWrapper (the training time limit), over ``episodes`` episodes from env resets."""
    import jax
    import jax.numpy as jnp

    from envs_mjx.core import EpisodeWrapper

    env = EpisodeWrapper(_env(grid_size, episode_length))

    def one(key):
        reset_key, act_key = jax.random.split(key)
        state = env.reset(reset_key)

        def body(carry, key):
            state, score, finished = carry
            state = env.step(state, env.action_spec.sample(key))
            done = state.info["episode_done"] & ~finished
            score = jnp.where(done, state.info["last_episode"]["score"], score)
            return (state, score, finished | done), None

        init = (state, jnp.zeros(()), jnp.zeros((), bool))
        (_, score, finished), _ = jax.lax.scan(body, init,
                                               jax.random.split(act_key, episode_length))
        return score, finished

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    score, finished = jax.jit(jax.vmap(one))(keys)
    assert bool(np.all(np.asarray(finished))), "every episode ends within its time limit"
    score = np.asarray(score, np.float64)
    return float(score.mean()), float(score.std(ddof=1) / np.sqrt(len(score)))


def report(grid_size: int, episode_length: int, episodes: int = 100_000) -> dict:
    bound = blind_optimum(grid_size, episode_length)
    mc, se = random_walk_monte_carlo(grid_size, episode_length, episodes)
    return {"grid_size": grid_size, "episode_length": episode_length,
            "blind_optimum_lower": bound.lower, "blind_optimum_upper": bound.upper,
            "blind_optimum_exact": bound.exact,
            "witness_success_in_env": open_loop_success(grid_size, episode_length, bound.paths),
            "random_walk_exact": random_walk_success(grid_size, episode_length),
            "random_walk_monte_carlo": mc, "random_walk_monte_carlo_se": se,
            "random_walk_episodes": episodes}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid_size", type=int, default=5)
    parser.add_argument("--episode_length", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=100_000,
                        help="Monte-Carlo episodes of the random walk")
    args = parser.parse_args(argv)
    json.dump(report(args.grid_size, args.episode_length, args.episodes), sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
