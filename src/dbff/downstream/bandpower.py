"""Signal -> cost, steps 1-4 of the recipe in :mod:`dbff.downstream.costs`: the IMU (and shock) series
resampled to a fixed rate, the Welch bandpower over a centred window, and its normalisation
statistics (fitted quantiles or HDIF's published ones)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from dbff.errors import InputError

if TYPE_CHECKING:
    from dbff.sources.base import Run, TimeSeries


@dataclass(frozen=True)
class BandStats:
    """Normalisation statistics of one bandpower: ``lo`` / ``hi`` map to cost 0 / 1."""

    lo: float
    hi: float
    mean: float = math.nan
    std: float = math.nan
    n: int = 0
    """Bandpower samples the statistics came from (0: published values)."""

    def normalise(self, bp: np.ndarray) -> np.ndarray:
        """``clip((bp - lo) / (hi - lo), 0, 1)``; NaN stays NaN."""
        span = max(self.hi - self.lo, 1e-12)
        return np.clip((np.asarray(bp, dtype=np.float64) - self.lo) / span, 0.0, 1.0)


HDIF_IMU_STATS = BandStats(lo=1.42586, hi=15.10279, mean=4.971, std=2.971, n=0)
"""HDIF's published statistics of the 1-30 Hz vertical-acceleration bandpower (the
castacks/learned_cost_map release)."""


@dataclass(frozen=True)
class CostConfig:
    """The cost-label recipe (see the module docstring for each step)."""

    rate_hz: float = 100.0
    """Fixed rate (Hz) every series is resampled to (HDIF: 100)."""
    window_s: float = 1.0
    """Bandpower window (s), centred on each time."""
    nperseg: int | None = None
    """Samples per Welch segment; None: the whole window (one Hann segment, HDIF's effective choice)."""
    band_hz: tuple[float, float] = (1.0, 30.0)
    """Integrated band (Hz), both ends included."""
    shock_weight: float = 0.0
    """Weight of the shock-travel bandpower term (0: IMU only)."""
    shock_band_hz: tuple[float, float] = (1.0, 20.0)
    """Band (Hz) of the shock term (shock travel is logged at 50 Hz: Nyquist 25 Hz)."""
    normalisation: Literal["fit", "hdif"] = "fit"
    """``fit``: quantiles of the training runs; ``hdif``: :data:`HDIF_IMU_STATS` (HDIF recipe only)."""
    quantiles: tuple[float, float] = (0.01, 0.99)
    """Quantiles of the training bandpower that map to cost 0 and 1 (``fit``)."""
    min_speed_mps: float = 0.5
    """Samples slower than this are left out of the fitted statistics (standing still is noise)."""
    speed_source: Literal["poses", "wheels"] = "poses"
    """Speed attached to the cells: the estimated trajectory's, or the mean wheel speed."""
    footprint: Literal["tyres", "body"] = "tyres"
    """Which cells a pose covers: the four tyre patches, or one body rectangle."""
    wheelbase_m: float = 2.0
    track_m: float = 1.3
    tyre_length_m: float = 0.2
    """Contact patch length (m) along the heading."""
    tyre_width_m: float = 0.25
    body_length_m: float = 2.6
    body_width_m: float = 1.5

    def __post_init__(self) -> None:
        lo, hi = self.band_hz
        if not (0 <= lo < hi <= self.rate_hz / 2):
            raise InputError(f"costs.band_hz: need 0 <= low < high <= rate_hz / 2 = {self.rate_hz / 2}, got {list(self.band_hz)}")
        n = self.window_samples
        if n < 8:
            raise InputError(f"costs: window_s * rate_hz = {n} samples; need at least 8")
        if self.nperseg is not None and not 8 <= self.nperseg <= n:
            raise InputError(f"costs.nperseg: must lie in [8, {n}] (the window), got {self.nperseg}")
        if self.shock_weight < 0:
            raise InputError(f"costs.shock_weight: must be >= 0, got {self.shock_weight}")
        q0, q1 = self.quantiles
        if not 0 <= q0 < q1 <= 1:
            raise InputError(f"costs.quantiles: need 0 <= q0 < q1 <= 1, got {list(self.quantiles)}")
        if self.normalisation == "hdif" and not self.is_hdif_recipe():
            raise InputError(
                "costs.normalisation='hdif': HDIF's published statistics hold only for its own recipe "
                "(rate_hz 100, window_s 1, nperseg null, band_hz [1, 30], shock_weight 0)"
            )
        for name in ("wheelbase_m", "track_m", "tyre_length_m", "tyre_width_m", "body_length_m", "body_width_m"):
            if not getattr(self, name) > 0:
                raise InputError(f"costs.{name}: must be > 0, got {getattr(self, name)}")

    @property
    def window_samples(self) -> int:
        """Samples per bandpower window."""
        return int(round(self.window_s * self.rate_hz))

    def is_hdif_recipe(self) -> bool:
        """True when the bandpower is computed exactly as HDIF's published statistics were."""
        return (self.rate_hz == 100.0 and self.window_s == 1.0 and self.nperseg in (None, 100)
                and tuple(self.band_hz) == (1.0, 30.0) and self.shock_weight == 0)

    def rects(self) -> np.ndarray:
        """``(R, 4)`` footprint rectangles in the vehicle frame: centre x, y (m), length, width (m)."""
        if self.footprint == "body":
            return np.array([[0.0, 0.0, self.body_length_m, self.body_width_m]])
        hx, hy = self.wheelbase_m / 2, self.track_m / 2
        return np.array([[sx * hx, sy * hy, self.tyre_length_m, self.tyre_width_m]
                         for sx in (1, -1) for sy in (1, -1)])


@dataclass
class CostStats:
    """Normalisation statistics stored with a labelled dataset."""

    imu: BandStats
    shock: BandStats | None = None
    source: str = "fit"
    """``fit`` (computed on ``runs``), ``hdif`` (published), or where they were copied from."""
    runs: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (NaN as None, so stored attributes compare equal)."""

        def band(b: BandStats) -> dict[str, Any]:
            return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(b).items()}

        return {"imu": band(self.imu), "shock": band(self.shock) if self.shock else None,
                "source": self.source, "runs": list(self.runs)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> CostStats:
        def band(b: dict[str, Any]) -> BandStats:
            return BandStats(**{k: (math.nan if v is None else v) for k, v in b.items()})

        return CostStats(band(d["imu"]), band(d["shock"]) if d.get("shock") else None,
                         d.get("source", "fit"), list(d.get("runs", [])))


def bandpower(x: np.ndarray, fs: float, band: tuple[float, float], nperseg: int | None = None) -> np.ndarray:
    """Welch bandpower of ``x`` ``(..., n)`` over ``band`` (Hz, inclusive), one value per leading
    index: Hann window, ``nperseg`` samples per segment (None: all ``n``), mean removed, PSD
    integrated with Simpson's rule (units of ``x`` squared)."""
    from scipy.integrate import simpson
    from scipy.signal import welch

    x = np.asarray(x, dtype=np.float64)
    n = x.shape[-1]
    f, psd = welch(x, fs=fs, window="hann", nperseg=nperseg or n, detrend="constant", axis=-1)
    sel = (f >= band[0] - 1e-9) & (f <= band[1] + 1e-9)
    if sel.sum() < 2:
        raise InputError(f"costs: band {list(band)} Hz holds fewer than 2 frequency bins at fs={fs}, nperseg={nperseg or n}")
    return simpson(psd[..., sel], x=f[sel], axis=-1)


def resample_series(t: np.ndarray, values: np.ndarray, rate_hz: float, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t_grid (K,), values (K, C), valid (K,))`` at ``rate_hz`` from a possibly jittery series:
    interpolated onto its own rounded rate, then polyphase-resampled (anti-aliased). ``valid`` is
    False inside gaps of the raw series (steps longer than 2.5 raw periods)."""
    from scipy.signal import resample_poly

    t = np.asarray(t, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64).reshape(t.shape[0], -1)
    if t.shape[0] < 4 or not np.all(np.diff(t) > 0):
        raise InputError(f"{where}: need at least 4 strictly increasing samples to resample")
    if not np.isfinite(v).all():
        raise InputError(f"{where}: has NaN or inf values")
    step = float(np.median(np.diff(t)))
    fs_raw = max(1, int(round(1.0 / step)))
    tu = t[0] + np.arange(int(np.floor((t[-1] - t[0]) * fs_raw)) + 1) / fs_raw
    vu = np.stack([np.interp(tu, t, v[:, c]) for c in range(v.shape[1])], axis=1)
    gap_starts = np.flatnonzero(np.diff(t) > 2.5 * step)
    fs_out = int(round(rate_hz))
    g = math.gcd(fs_raw, fs_out)
    up, down = fs_out // g, fs_raw // g
    out = resample_poly(vu, up, down, axis=0, padtype="line") if (up, down) != (1, 1) else vu
    tg = t[0] + np.arange(out.shape[0]) / fs_out
    keep = tg <= t[-1] + 1e-9
    tg, out = tg[keep], out[keep]
    valid = np.ones(tg.shape, bool)
    for i in gap_starts:
        valid &= ~((tg > t[i]) & (tg < t[i + 1]))
    return tg, out, valid


@dataclass
class CostSeries:
    """Per-run bandpowers on the fixed-rate grid (window centres)."""

    t: np.ndarray
    """``(K,)`` s."""
    bp_imu: np.ndarray
    """``(K,)`` vertical-acceleration bandpower ((m/s^2)^2)."""
    bp_shock: np.ndarray | None
    """``(K,)`` mean shock-travel bandpower (m^2), or None without the shock term."""
    valid: np.ndarray
    """``(K,)`` bool: the whole window had data."""
    speed: np.ndarray
    """``(K,)`` m/s."""

    def cost(self, cfg: CostConfig, stats: CostStats) -> np.ndarray:
        """``(K,)`` normalised cost in [0, 1] (NaN where not valid)."""
        c = stats.imu.normalise(self.bp_imu)
        if cfg.shock_weight > 0:
            if self.bp_shock is None or stats.shock is None:
                raise InputError("costs: the shock term needs shock bandpowers and shock statistics")
            c = (c + cfg.shock_weight * stats.shock.normalise(self.bp_shock)) / (1.0 + cfg.shock_weight)
        return np.where(self.valid, c, np.nan)


def _windowed_bandpower(t_grid: np.ndarray, x: np.ndarray, valid: np.ndarray, cfg: CostConfig,
                        band: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Bandpower of the centred window at every grid time, ``(K,)``, and which windows are valid."""
    from numpy.lib.stride_tricks import sliding_window_view

    n = cfg.window_samples
    K = t_grid.shape[0]
    out = np.full(K, np.nan)
    ok = np.zeros(K, bool)
    if K < n:
        return out, ok
    half = n // 2  # window of time k covers samples [k - half, k - half + n)
    windows = sliding_window_view(x, n)  # (K - n + 1, n): window j starts at sample j
    bad = ~sliding_window_view(valid, n).all(axis=1)
    bp = bandpower(windows, cfg.rate_hz, band, cfg.nperseg)
    out[half: half + bp.shape[0]] = np.where(bad, np.nan, bp)
    ok[half: half + bp.shape[0]] = ~bad
    return out, ok


def run_costs(run: Run, cfg: CostConfig) -> CostSeries:
    """The bandpower series of one run (IMU, plus shocks when ``cfg.shock_weight > 0``)."""
    imu: TimeSeries = run.require("imu")  # type: ignore[assignment]
    if "az" not in imu.columns:
        raise InputError(f"run {run.name!r}: IMU has no 'az' column (columns: {', '.join(imu.columns)})")
    where = f"run {run.name!r} imu"
    tg, az, valid = resample_series(imu.t, imu.values[:, imu.columns.index("az")], cfg.rate_hz, where)
    bp_imu, ok = _windowed_bandpower(tg, az[:, 0], valid, cfg, cfg.band_hz)
    bp_shock = None
    if cfg.shock_weight > 0:
        shock: TimeSeries = run.require("shock")  # type: ignore[assignment]
        ts, sv, svalid = resample_series(shock.t, shock.values, cfg.rate_hz, f"run {run.name!r} shock")
        # Onto the IMU grid (both are at rate_hz; the phases may differ by under one sample).
        bps = []
        for c in range(sv.shape[1]):
            x = np.interp(tg, ts, sv[:, c])
            inside = np.interp(tg, ts, svalid.astype(float)) > 0.999
            inside &= (tg >= ts[0]) & (tg <= ts[-1])
            b, okc = _windowed_bandpower(tg, x, inside, cfg, cfg.shock_band_hz)
            bps.append(b)
            ok &= okc
        bp_shock = np.mean(bps, axis=0)
    if cfg.speed_source == "wheels":
        wheel: TimeSeries = run.require("wheel_speed")  # type: ignore[assignment]
        speed = np.interp(tg, wheel.t, np.abs(wheel.values).mean(axis=1))
    else:
        inside = (tg >= run.poses.t[0]) & (tg <= run.poses.t[-1])
        speed = np.where(inside, run.poses.speed(np.clip(tg, run.poses.t[0], run.poses.t[-1])), np.nan)
    return CostSeries(tg, bp_imu, bp_shock, ok, speed)


def fit_stats(series: Sequence[CostSeries], cfg: CostConfig, runs: Sequence[str] = ()) -> CostStats:
    """Normalisation statistics from the training runs' series (see :class:`CostConfig`)."""
    if cfg.normalisation == "hdif":
        return CostStats(HDIF_IMU_STATS, None, "hdif", [])

    def band(values: list[np.ndarray], what: str) -> BandStats:
        v = np.concatenate(values) if values else np.zeros(0)
        v = v[np.isfinite(v)]
        if v.size < 10:
            raise InputError(f"costs: only {v.size} moving {what} windows in the training runs {list(runs)}; "
                             f"cannot fit normalisation statistics (lower costs.min_speed_mps?)")
        lo, hi = np.quantile(v, cfg.quantiles)
        return BandStats(float(lo), float(hi), float(v.mean()), float(v.std()), int(v.size))

    moving = [s.valid & (np.nan_to_num(s.speed) >= cfg.min_speed_mps) for s in series]
    imu = band([s.bp_imu[m] for s, m in zip(series, moving)], "IMU")
    shock = None
    if cfg.shock_weight > 0:
        shock = band([s.bp_shock[m] for s, m in zip(series, moving) if s.bp_shock is not None], "shock")
    return CostStats(imu, shock, "fit", list(runs))
