"""The torso reference of ``noisy_monkey``: a point mass on a rigid rod swinging hold to hold.

The original task follows a recorded gibbon trajectory that is neither published nor licensed, so
this project generates its own (docs/tasks.md §5.7). A point mass hangs from the current handhold
on a massless rod of length ρ = 0.5 m. Handholds stand at x_k = 0.65·k m (k = 0…10), all at
z = 1.1 m. Each swing is a frictionless pendulum with amplitude θ₀, sin θ₀ = 0.65 / (2ρ): at the
front turning point (+θ₀ about hold k−1) the mass is exactly halfway between holds k−1 and k, at
rest, which is −θ₀ about hold k, so the pivot moves there with no jump in position or velocity
and the next swing starts from rest. The first swing starts at the bottom under hold 0 with the
speed that carries it to +θ₀ (a quarter period); swings 2…10 are half periods. After the last
swing the mass goes on swinging about hold 10 for 60 more samples. Samples are taken at 60 Hz.

The pendulum is solved in closed form (Jacobi elliptic functions, so energy is conserved
exactly): with k = sin(θ₀/2), ω = √(g/ρ) and K the complete elliptic integral of the first kind,
a swing from −θ₀ that started s seconds ago is at θ = −2 asin(k · sn(K − ω s)), the first swing
at θ = 2 asin(k · sn(ω s)).

Run ``python -m envs_mjx.tasks.make_monkey_reference`` to (re)write the shipped file;
``--check`` only compares. The output is float32 (L, 3) world positions (x, y = 0, z).
"""

from __future__ import annotations

import argparse
import importlib.resources
import pathlib
import sys

import numpy as np
from scipy import special

ROD_LENGTH = 0.5         # ρ, m
HOLD_SPACING = 0.65      # m between consecutive handholds
NUM_HOLDS = 11           # handholds k = 0…10
HOLD_HEIGHT = 1.1        # m
GRAVITY = 9.81           # m/s², MuJoCo's default
RATE = 60                # samples per second (the policy rate)
HANGING_STEPS = 60       # samples appended after the last swing
FILE_NAME = "noisy_monkey_reference.npy"


def amplitude() -> float:
    """θ₀: the front turning point of a swing is halfway to the next hold."""
    return float(np.arcsin(HOLD_SPACING / (2 * ROD_LENGTH)))


def hold_positions() -> np.ndarray:
    """(NUM_HOLDS, 3) handhold positions; y alternates +0.16 (left hand, even k) / −0.16."""
    k = np.arange(NUM_HOLDS)
    y = np.where(k % 2 == 0, 0.16, -0.16)
    return np.stack([HOLD_SPACING * k, y, np.full(NUM_HOLDS, HOLD_HEIGHT)], axis=1)


def swing_times() -> tuple[float, float]:
    """(quarter period, half period) of the pendulum with amplitude θ₀, in seconds."""
    m = np.sin(amplitude() / 2) ** 2                  # scipy's parameter m = k²
    quarter = special.ellipk(m) / np.sqrt(GRAVITY / ROD_LENGTH)
    return float(quarter), float(2 * quarter)


def _sn(u: np.ndarray, m: float) -> np.ndarray:
    return special.ellipj(u, m)[0]


def rod_angles(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pivot hold index, rod angle from straight down, positive towards +x) at each time."""
    theta0 = amplitude()
    k, m = np.sin(theta0 / 2), np.sin(theta0 / 2) ** 2
    omega = np.sqrt(GRAVITY / ROD_LENGTH)
    quarter, half = swing_times()
    kk = special.ellipk(m)
    first = times < quarter
    # swings after the first, counted from 1; the swing about hold 10 never ends
    later = np.minimum(np.floor((times - quarter) / half).astype(int), NUM_HOLDS - 2)
    later = np.where(first, 0, later)
    since = times - quarter - later * half
    pivot = np.where(first, 0, later + 1)
    angle = np.where(first, 2 * np.arcsin(k * _sn(omega * times, m)),
                     -2 * np.arcsin(k * _sn(kk - omega * since, m)))
    return pivot, angle


def reference() -> np.ndarray:
    """float32 (L, 3) torso reference: every 1/60 s of the ten swings, then 60 more samples."""
    quarter, half = swing_times()
    last_swing_end = quarter + (NUM_HOLDS - 2) * half
    steps = int(np.floor(last_swing_end * RATE)) + 1 + HANGING_STEPS
    times = np.arange(steps) / RATE
    pivot, angle = rod_angles(times)
    x = HOLD_SPACING * pivot + ROD_LENGTH * np.sin(angle)
    z = HOLD_HEIGHT - ROD_LENGTH * np.cos(angle)
    return np.stack([x, np.zeros_like(x), z], axis=1).astype(np.float32)


def shipped_path() -> pathlib.Path:
    return pathlib.Path(str(importlib.resources.files("envs_mjx.tasks") / FILE_NAME))


def load_shipped() -> np.ndarray:
    return np.load(shipped_path())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="compare with the shipped file instead of writing it")
    args = parser.parse_args(argv)
    generated = reference()
    path = shipped_path()
    if args.check:
        same = path.exists() and np.array_equal(np.load(path), generated)
        print(f"{path}: {'up to date' if same else 'differs from the generated reference'}")
        return 0 if same else 1
    np.save(path, generated)
    print(f"wrote {path}: {generated.shape[0]} samples")
    return 0


if __name__ == "__main__":
    sys.exit(main())
