"""epsilon at delta of a run's Gaussian releases, from Google's `dp-accounting` (its RDP accountant;
docs/dependencies.md says why this library).

Every release of a `--dp` run is a Gaussian mechanism of the same noise multiplier z on a query of L2 sensitivity 1
(in units of its bound: C for the update sum, sqrt(M) for the S_m sums), with every client taking part (no sampling
amplification is claimed), so the run's privacy loss is the self-composition of `releases` Gaussian(z) events."""

from __future__ import annotations

import functools
import math

from modfl.errors import ConfigError


def _library():
    try:
        import dp_accounting
    except ImportError:
        raise ConfigError("--dp needs the dp-accounting package for its privacy accountant; install it with "
                          "pip install 'modfl[privacy]' (bin/bootstrap does)") from None
    return dp_accounting


def check_available() -> None:
    """Refuse a --dp run before anything is built when the accountant's library is missing."""
    _library()


@functools.lru_cache(maxsize=4096)
def epsilon(noise_multiplier: float, releases: int, delta: float) -> float:
    """epsilon at `delta` after `releases` Gaussian(z) mechanisms (RDP accountant, its default orders)."""
    if releases <= 0:
        return 0.0
    dp = _library()
    event = dp.SelfComposedDpEvent(dp.GaussianDpEvent(noise_multiplier), releases)
    acc = dp.rdp.RdpAccountant()
    acc.compose(event)
    return float(acc.get_epsilon(delta))


def noise_for_epsilon(target: float, releases: int, delta: float, tol: float = 1e-4) -> float:
    """The smallest noise multiplier z (to `tol` relative) whose `releases` Gaussian(z) mechanisms stay within epsilon
    `target` at `delta`: what `modfl cost --target-epsilon` prints, so a suite can fix z for a run of known length.
    epsilon falls as z grows, so a bisection on z finds it."""
    if not math.isfinite(target) or target <= 0:
        raise ConfigError(f"--target-epsilon must be a finite number > 0 (got {target:g})")
    if releases <= 0:
        return 0.0
    lo, hi = 1e-3, 1.0
    if epsilon(lo, releases, delta) <= target:
        return lo           # (almost) no noise is needed for so large a target
    while epsilon(hi, releases, delta) > target:
        lo, hi = hi, hi * 2
        if hi > 1e6:
            raise ConfigError(f"no noise multiplier up to 1e6 keeps {releases} releases within epsilon {target:g} "
                              f"at delta {delta:g}")
    while hi - lo > tol * hi:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if epsilon(mid, releases, delta) > target else (lo, mid)
    # rounded up to 4 decimals, so the figure a user copies into a config stays within the target
    return math.ceil(hi * 1e4) / 1e4
