"""experiments/blind_nav_bounds.py: the blind optimum and the random-walk success of blind_nav,
against hand-counted tiny grids and against the env itself."""

import pytest

from experiments import blind_nav_bounds as bounds


def test_exact_blind_optimum_of_hand_counted_grids():
    # 2 x 2: one step reaches one of the 3 other cells, two steps two, three steps all (a cycle).
    assert bounds.exact_blind_optimum(2, 1) == pytest.approx(1 / 3)
    assert bounds.exact_blind_optimum(2, 2) == pytest.approx(2 / 3)
    assert bounds.exact_blind_optimum(2, 3) == pytest.approx(1.0)
    # 3 x 3, 8 steps: colour the cells like a chess board; the 5 corner-and-centre cells can
    # start a path through all 9 cells, the 4 edge middles cannot (a path alternates colours,
    # so it would need 5 edge-coloured cells): they visit at most 7 of their 8 other cells.
    assert bounds.exact_blind_optimum(3, 8) == pytest.approx((5 * 8 + 4 * 7) / (9 * 8))


def test_bound_meets_the_exhaustive_search_where_paths_exist():
    for n, t in [(2, 2), (3, 4), (3, 6), (4, 9)]:
        bound = bounds.blind_optimum(n, t)
        assert bound.exact and bound.lower == pytest.approx(min(t, n * n - 1) / (n * n - 1))
        assert bound.lower == pytest.approx(bounds.exact_blind_optimum(n, t))
    # Where no simple path of 8 edges starts at an edge middle, the witnesses fall short of the
    # bound and match the exhaustive search.
    bound = bounds.blind_optimum(3, 8)
    assert not bound.exact and bound.upper == 1.0
    assert bound.lower == pytest.approx(bounds.exact_blind_optimum(3, 8))


def test_the_settings_in_the_results():
    five = bounds.blind_optimum(5, 10)
    assert five.exact and five.lower == pytest.approx(10 / 24)
    seven = bounds.blind_optimum(7, 40)
    assert seven.exact and seven.lower == pytest.approx(40 / 48)
    for start, path in enumerate(seven.paths):  # simple paths of 40 moves, one cell a move
        assert len(path) == 40 and len(set(path)) == 40 and start not in path
        cells = [start, *path]
        assert all(abs(a % 7 - b % 7) + abs(a // 7 - b // 7) == 1 for a, b in zip(cells, cells[1:]))


def test_witness_walks_succeed_in_the_env_as_counted():
    bound = bounds.blind_optimum(3, 8)
    assert bounds.open_loop_success(3, 8, bound.paths) == pytest.approx(bound.lower)
    bound = bounds.blind_optimum(5, 10)
    assert bounds.open_loop_success(5, 10, bound.paths) == pytest.approx(10 / 24)


def test_random_walk_exact_and_in_the_env():
    # 2 x 2, one step: 2 of the 4 actions move, each to one adjacent cell; the diagonal cell is
    # out of reach: (1/4 + 1/4 + 0) / 3.
    assert bounds.random_walk_success(2, 1) == pytest.approx(1 / 6)
    exact = bounds.random_walk_success(3, 5)
    mc, se = bounds.random_walk_monte_carlo(3, 5, episodes=20_000)
    assert abs(mc - exact) < 4 * se
