"""How well a model predicts the platform: time alignment, per-sample errors, statistics.

Pure numpy: arrays in, arrays and small dataclasses out; no files, no printing. The CLI
(``hsa evaluate``) reads recordings into :class:`Samples` and renders what comes back.

Conventions (DESIGN.md "Geometry" and "The model"):

* every error is *estimated - observed*;
* lengths per HSA in mm (A, B, C, D) and pooled over the four;
* position error is the Euclidean distance between the predicted and observed platform
  centre in frame B, in mm and in % of the model's rest length (``Model.rest_length_mm``);
* alpha (bending angle) error in degrees;
* phi (bending direction) error in degrees wrapped to (-180, 180], computed only where the
  *observed* alpha exceeds ``phi_min_alpha_deg`` (phi is undefined for a straight
  platform); the number of samples left out is reported;
* yaw (twist of the platform about its normal) error in degrees wrapped to (-180, 180]:
  observed yaw by swing-twist decomposition of the platform-in-base rotation about the
  base normal (``kinematics.yaw_from_rotation``), predicted yaw from the model's twist law
  (zero for a model without a ``[twist]`` section);
* the fitted range: a model file with a ``[range]`` section says which samples lie outside
  the angles it was fitted on (``prediction.extrapolating``); the statistics are reported
  for the samples within and outside it.

Predictions come from ``prediction.model_pose`` (twist-aware when the model has ``[twist]``
or rigid ends, the paper's kinematics otherwise). Each model is evaluated under a role
(``model``, ``baseline``, ``compare_1``, ...) and carries its file name (``model_name``).

Statistics (:class:`Stats`): mean, sample standard deviation (ddof=1; NaN for fewer than
two samples), min, max, root mean square, and p95 = the 95th percentile of the *absolute*
error (linear interpolation): 95 % of samples are at most this far off.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import PurePath

import numpy as np

from hsa_cli.errors import InputError, RecordingError
from hsa_cli.model import HSA_NAMES, Model, Offset

DEFAULT_PHI_MIN_ALPHA_DEG = 2.0
UNKNOWN_SPEED = "unknown"
# Samples per block of the evaluation (observe, predict, errors): the temporaries of a block
# stay small whatever the recording's length. A multiple of kinematics.FK_BLOCK and
# YAW_BLOCK (tests pin it), so the forward kinematics' own blocks fall where one call on
# the whole array puts them and the numbers are the same bits.
EVAL_BLOCK = 16_384
# What an Evaluation keeps per sample (see evaluate): "stats" the errors and what groups
# them (all the statistics need), "rows" also each sample's time and servo angles (the
# --csv table), "all" also the observed and predicted quantities (the --plot figures).
KEEP_LEVELS = ("stats", "rows", "all")

# ---------------------------------------------------------------------------------------
# Statistics


@dataclass(frozen=True)
class Stats:
    """Summary of one error quantity over n samples (units of the quantity)."""

    mean: float
    sd: float
    min: float
    max: float
    rmse: float
    p95: float
    n: int

    def as_dict(self) -> dict[str, float]:
        """The JSON ``S`` object: mean, sd, min, max, rmse, p95 (NaN stays NaN -> null)."""
        return {
            "mean": self.mean,
            "sd": self.sd,
            "min": self.min,
            "max": self.max,
            "rmse": self.rmse,
            "p95": self.p95,
        }


def stats_of(values: np.ndarray) -> Stats:
    """Statistics of a flat array of errors; NaN everywhere when it is empty.

    values: any shape, flattened; must be finite (callers drop undefined samples first).
    """
    x = np.asarray(values, dtype=float).ravel()
    n = int(x.size)
    if n == 0:
        nan = math.nan
        return Stats(nan, nan, nan, nan, nan, nan, 0)
    # one scratch array for x*x and then |x| (the percentile partitions it in place): the
    # same numbers as np.mean(x * x) and np.percentile(np.abs(x), 95), one copy fewer
    scratch = np.multiply(x, x)
    rmse = float(np.sqrt(np.mean(scratch)))
    p95 = float(np.percentile(np.abs(x, out=scratch), 95.0, overwrite_input=True))
    return Stats(
        mean=float(np.mean(x)),
        sd=float(np.std(x, ddof=1)) if n > 1 else math.nan,
        min=float(np.min(x)),
        max=float(np.max(x)),
        rmse=rmse,
        p95=p95,
        n=n,
    )


# ---------------------------------------------------------------------------------------
# Time alignment


@dataclass(frozen=True)
class Alignment:
    """Servo angles at motion-capture sample times.

    theta_deg: (K, 4) angles at the kept samples; kept: (N,) bool mask over the input
    samples; n_dropped: samples outside the servo time range (N - K).
    """

    theta_deg: np.ndarray
    kept: np.ndarray
    n_dropped: int


def aligned_angles(
    sample_time_s: np.ndarray,
    servo_time_s: np.ndarray,
    servo_theta_deg: np.ndarray,
    lag_s: float = 0.0,
) -> Alignment:
    """Servo angles linearly interpolated to each motion-capture sample time.

    sample_time_s: (N,) mocap sample times (s, the recorder's clock); servo_time_s: (M,)
    servo-state times on the same clock; servo_theta_deg: (M, 4).
    lag_s: known delay of the motion capture behind the servo log: the mocap sample stamped
    t shows the platform as it was at t - lag_s, so it is paired with theta(t - lag_s).
    Servo states with an unknown angle (NaN: channel off) are ignored. Samples whose
    t - lag_s lies outside [servo_time_s[0], servo_time_s[-1]] are dropped (no
    extrapolation) and counted. Raises RecordingError when nothing overlaps.
    """
    t = np.asarray(sample_time_s, dtype=float).ravel()
    ts = np.asarray(servo_time_s, dtype=float).ravel()
    th = np.asarray(servo_theta_deg, dtype=float).reshape(-1, 4)
    if ts.size == 0:
        raise RecordingError(
            "no servo angles (hsa.ServoState) to align the poses with; "
            "expected a recording made with the servos logged"
        )
    if th.shape[0] != ts.size:
        raise InputError(f"servo times ({ts.size}) and angles ({th.shape[0]}) differ in length")
    finite = np.isfinite(ts) & np.isfinite(th).all(axis=1)
    if not finite.all():  # e.g. a channel still off (0 us) before the first target
        ts, th = ts[finite], th[finite]
        if ts.size == 0:
            raise RecordingError(
                "no servo state with all four angles known (every "
                "hsa.ServoState has a channel off or a NaN angle)"
            )
    order = np.argsort(ts, kind="stable")
    if np.any(order[1:] < order[:-1]):  # out-of-order log: interp needs increasing times
        ts, th = ts[order], th[order]
    tq = t - float(lag_s)
    kept = (tq >= ts[0]) & (tq <= ts[-1])
    n_kept = int(np.count_nonzero(kept))
    if t.size and n_kept == 0:
        raise RecordingError(
            f"time ranges do not overlap: poses span {t.min():.3f}..{t.max():.3f} s, servo "
            f"angles {ts[0]:.3f}..{ts[-1]:.3f} s (lag {lag_s:g} s); expected poses logged "
            "while the servos were"
        )
    tk = tq[kept] if n_kept < t.size else tq
    if ts.size == 1:
        out = np.repeat(th, tk.size, axis=0)
    else:
        # One searchsorted for all four channels (np.interp would search four times), in
        # blocks of EVAL_BLOCK samples: the temporaries stay small (same numbers).
        out = np.empty((tk.size, 4))
        for i0 in range(0, tk.size, EVAL_BLOCK):
            tb = tk[i0 : i0 + EVAL_BLOCK]
            i = np.clip(np.searchsorted(ts, tb, side="right") - 1, 0, ts.size - 2)
            span = ts[i + 1] - ts[i]
            w = np.divide(tb - ts[i], span, out=np.zeros_like(tb), where=span > 0)
            out[i0 : i0 + EVAL_BLOCK] = th[i] + w[:, None] * (th[i + 1] - th[i])
    return Alignment(out, kept, int(t.size - n_kept))


def paired_indices(base_key: np.ndarray, platform_key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ib, ip) of the samples both bodies have (same frame number), in order.

    base_key: (Nb,), platform_key: (Np,) integer frame numbers (or exact times).
    """
    b = np.asarray(base_key)
    p = np.asarray(platform_key)
    if b.shape == p.shape and np.array_equal(b, p):  # the usual case: every frame has both
        idx = np.arange(b.size)
        return idx, idx
    _common, ib, ip = np.intersect1d(b, p, assume_unique=False, return_indices=True)
    return ib, ip


# ---------------------------------------------------------------------------------------
# Samples


@dataclass(frozen=True)
class Samples:
    """Evaluation input: one row per motion-capture sample (or per settled sweep state).

    time_s (N,) s; theta_deg (N, 4) servo angles aligned to the sample; base/platform
    positions (N, 3) in mm and quaternions (N, 4) xyzw, mocap world frame; speed_rpm (N,)
    the run's servo speed (NaN when unknown); source (N,) int index of the recording.
    """

    time_s: np.ndarray
    theta_deg: np.ndarray
    base_position_mm: np.ndarray
    base_quat_xyzw: np.ndarray
    platform_position_mm: np.ndarray
    platform_quat_xyzw: np.ndarray
    speed_rpm: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return int(self.time_s.size)

    def take(self, index: np.ndarray | slice) -> Samples:
        """The rows selected by a bool mask, integer index array or slice (a view)."""
        return Samples(*(getattr(self, f)[index] for f in _SAMPLE_FIELDS))

    @classmethod
    def concat(cls, parts: Sequence[Samples]) -> Samples:
        """Rows of several recordings stacked in order."""
        if not parts:
            raise InputError("no samples to evaluate")
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _SAMPLE_FIELDS))


_SAMPLE_FIELDS = (
    "time_s",
    "theta_deg",
    "base_position_mm",
    "base_quat_xyzw",
    "platform_position_mm",
    "platform_quat_xyzw",
    "speed_rpm",
    "source",
)


class SampleRows:
    """What an :class:`Evaluation` keeps of its samples, one row per sample: the recording
    index ``source`` (N,) int, the servo speed ``speed_rpm`` (N,) rpm (NaN unknown; stored
    as a small table and an index), and, when kept (``keep`` "rows" or "all"), ``time_s``
    (N,) s and ``theta_deg`` (N, 4). Asking for what was not kept is a ValueError.
    """

    __slots__ = ("_speed_index", "_speed_values", "_theta_deg", "_time_s", "source")

    def __init__(
        self,
        source: np.ndarray,
        speed_rpm: np.ndarray,
        time_s: np.ndarray | None = None,
        theta_deg: np.ndarray | None = None,
    ) -> None:
        speed = np.asarray(speed_rpm, dtype=float).reshape(-1)
        values: np.ndarray
        index: np.ndarray
        if speed.size and (np.all(speed == speed[0]) or np.all(np.isnan(speed))):
            values, index = speed[:1].copy(), np.zeros(speed.size, np.uint8)
        else:  # np.unique: one NaN for all the unknown speeds
            values, index = np.unique(speed, return_inverse=True)
        self._set(source, values, index, time_s, theta_deg)

    def _set(
        self,
        source: np.ndarray,
        speed_values: np.ndarray,
        speed_index: np.ndarray,
        time_s: np.ndarray | None,
        theta_deg: np.ndarray | None,
    ) -> None:
        src = np.asarray(source).reshape(-1)
        self.source = src.astype(_small_int(src), copy=False)
        index = np.asarray(speed_index).reshape(-1)
        self._speed_values = speed_values
        self._speed_index = index.astype(_small_int(index), copy=False)
        if (time_s is None) != (theta_deg is None):
            raise ValueError("time_s and theta_deg are kept together or not at all")
        self._time_s = time_s
        self._theta_deg = theta_deg

    @classmethod
    def of(cls, samples: Samples, keep: str = "all") -> SampleRows:
        """The rows of ``samples`` an evaluation with ``keep`` holds."""
        inputs = keep != "stats"
        return cls(
            samples.source,
            samples.speed_rpm,
            samples.time_s if inputs else None,
            samples.theta_deg if inputs else None,
        )

    def __len__(self) -> int:
        return int(self.source.size)

    @property
    def has_inputs(self) -> bool:
        """Whether each sample's time and servo angles were kept."""
        return self._time_s is not None

    @property
    def speed_rpm(self) -> np.ndarray:
        """(N,) servo speed of each sample's run, rpm (NaN unknown); a new array."""
        return self._speed_values[self._speed_index]

    @property
    def time_s(self) -> np.ndarray:
        """(N,) sample times, s."""
        return self._inputs("time_s", self._time_s)

    @property
    def theta_deg(self) -> np.ndarray:
        """(N, 4) servo angles aligned to each sample, deg."""
        return self._inputs("theta_deg", self._theta_deg)

    def _inputs(self, name: str, a: np.ndarray | None) -> np.ndarray:
        if a is None:
            raise ValueError(
                f"the samples' {name} were not kept (evaluate with keep='rows' or 'all')"
            )
        return a

    def take(self, index: np.ndarray | slice) -> SampleRows:
        """The rows selected by a bool mask, integer index array or slice."""
        out = SampleRows.__new__(SampleRows)
        out._set(
            self.source[index],
            self._speed_values,
            self._speed_index[index],
            None if self._time_s is None else self._time_s[index],
            None if self._theta_deg is None else self._theta_deg[index],
        )
        return out

    @classmethod
    def concat(cls, parts: Sequence[SampleRows]) -> SampleRows:
        """Rows of several evaluations stacked in order (inputs kept only if every part
        kept them)."""
        inputs = all(p.has_inputs for p in parts)
        # one table of speeds for all, each part's index mapped into it (sorted, NaN last)
        values = np.unique(np.concatenate([p._speed_values for p in parts]))
        small = np.min_scalar_type(values.size)
        out = cls.__new__(cls)
        out._set(
            np.concatenate([p.source for p in parts]),
            values,
            np.concatenate(
                [
                    np.searchsorted(values, p._speed_values).astype(small)[p._speed_index]
                    for p in parts
                ]
            ),
            np.concatenate([p.time_s for p in parts]) if inputs else None,
            np.concatenate([p.theta_deg for p in parts]) if inputs else None,
        )
        return out


def _small_int(a: np.ndarray) -> np.dtype:
    """The smallest integer dtype that holds every value of ``a`` (int64 when empty)."""
    if a.size == 0:
        return np.dtype(np.int64)
    return np.result_type(np.min_scalar_type(int(a.min())), np.min_scalar_type(int(a.max())))


@dataclass(frozen=True)
class SampleCounts:
    """Why samples were left out while building :class:`Samples` from one recording."""

    paired: int = 0  # frames with both bodies
    untracked: int = 0  # either body's tracking_valid False or a non-finite pose
    outside_servo_range: int = 0  # no servo angle at that time (alignment)


def samples_from_streams(
    base_time_s: np.ndarray,
    base_frame: np.ndarray,
    base_position_m: np.ndarray,
    base_quat_xyzw: np.ndarray,
    base_valid: np.ndarray,
    platform_frame: np.ndarray,
    platform_position_m: np.ndarray,
    platform_quat_xyzw: np.ndarray,
    platform_valid: np.ndarray,
    servo_time_s: np.ndarray,
    servo_theta_deg: np.ndarray,
    *,
    speed_rpm: float = math.nan,
    source: int = 0,
    lag_s: float = 0.0,
) -> tuple[Samples, SampleCounts]:
    """Samples of one continuous recording (a play or log run).

    Pairs base and platform by frame number, drops untracked or non-finite poses, aligns
    the servo angles to each sample time (see :func:`aligned_angles`) and converts the
    recording's metres to mm. Shapes: per body (N,), (N,), (N, 3), (N, 4), (N,) bool;
    servo (M,), (M, 4). When every frame is kept, the samples' times and quaternions are
    the arrays given (not copies: do not modify them).
    """
    ib, ip = paired_indices(base_frame, platform_frame)
    cols = [
        np.asarray(base_time_s, dtype=float),
        np.asarray(base_position_m, dtype=float),
        np.asarray(base_quat_xyzw, dtype=float),
        np.asarray(platform_position_m, dtype=float),
        np.asarray(platform_quat_xyzw, dtype=float),
    ]
    bv = np.asarray(base_valid, dtype=bool)
    pv = np.asarray(platform_valid, dtype=bool)
    if not (ib is ip and ib.size == cols[0].shape[0] == cols[3].shape[0]):
        # frames one body lacks: the paired rows, copied once (usually every frame has both:
        # paired_indices gives one arange for both, the arrays are used as given)
        cols = [c[ib] for c in cols[:3]] + [c[ip] for c in cols[3:]]
        bv, pv = bv[ib], pv[ip]
    t, bp, bq, pp, pq = cols
    good = (
        bv
        & pv
        & np.isfinite(bp).all(1)
        & np.isfinite(bq).all(1)
        & np.isfinite(pp).all(1)
        & np.isfinite(pq).all(1)
        & np.isfinite(t)
    )
    n_untracked = int(good.size - np.count_nonzero(good))
    rows = None if n_untracked == 0 else np.flatnonzero(good)  # None: every row
    if rows is not None and rows.size == 0:
        raise RecordingError(
            "no sample with both bodies tracked; expected the base and "
            "platform rigid bodies in the same frames"
        )
    al = aligned_angles(t if rows is None else t[rows], servo_time_s, servo_theta_deg, lag_s)
    if al.n_dropped:
        rows = np.flatnonzero(al.kept) if rows is None else rows[al.kept]

    def mm(a: np.ndarray) -> np.ndarray:  # the kept rows in mm (one new array)
        if rows is None:
            return a * 1000.0
        out = a[rows]
        out *= 1000.0
        return out

    def kept(a: np.ndarray) -> np.ndarray:
        return a if rows is None else a[rows]

    n = al.theta_deg.shape[0]
    samples = Samples(
        kept(t),
        al.theta_deg,
        mm(bp),
        kept(bq),
        mm(pp),
        kept(pq),
        np.full(n, float(speed_rpm)),
        np.full(n, int(source), dtype=np.int64),
    )
    return samples, SampleCounts(int(ib.size), n_untracked, al.n_dropped)


def samples_from_states(
    time_s: np.ndarray,
    theta_deg: np.ndarray,
    base_position_m: np.ndarray,
    base_quat_xyzw: np.ndarray,
    platform_position_m: np.ndarray,
    platform_quat_xyzw: np.ndarray,
    *,
    speed_rpm: float = math.nan,
    source: int = 0,
) -> Samples:
    """Samples of a sweep: one per settled state, its commanded angles and mean poses.

    Shapes (S,), (S, 4), (S, 3), (S, 4), (S, 3), (S, 4); positions in metres.
    """
    n = int(np.asarray(time_s).size)
    if n == 0:
        raise RecordingError("no settled sweep state to evaluate")
    return Samples(
        np.asarray(time_s, dtype=float),
        np.asarray(theta_deg, dtype=float).reshape(n, 4),
        np.asarray(base_position_m, dtype=float).reshape(n, 3) * 1000.0,
        np.asarray(base_quat_xyzw, dtype=float).reshape(n, 4),
        np.asarray(platform_position_m, dtype=float).reshape(n, 3) * 1000.0,
        np.asarray(platform_quat_xyzw, dtype=float).reshape(n, 4),
        np.full(n, float(speed_rpm)),
        np.full(n, int(source), dtype=np.int64),
    )


# ---------------------------------------------------------------------------------------
# Observed, predicted, errors


@dataclass(frozen=True)
class Quantities:
    """Lengths (N, 4) mm, platform position (N, 3) mm in frame B, alpha, phi and yaw (N,)
    deg (yaw: about the normal; zeros for a prediction without a twist law)."""

    lengths_mm: np.ndarray
    position_mm: np.ndarray
    alpha_deg: np.ndarray
    phi_deg: np.ndarray
    yaw_deg: np.ndarray

    @classmethod
    def empty(cls, n: int) -> Quantities:
        """Room for n samples (filled block by block)."""
        return cls(np.empty((n, 4)), np.empty((n, 3)), np.empty(n), np.empty(n), np.empty(n))

    def take(self, index: np.ndarray | slice) -> Quantities:
        return Quantities(*(getattr(self, f)[index] for f in _QUANTITY_FIELDS))

    def put(self, index: slice, q: Quantities) -> None:
        """Write ``q`` into the rows ``index``."""
        for f in _QUANTITY_FIELDS:
            getattr(self, f)[index] = getattr(q, f)

    @classmethod
    def concat(cls, parts: Sequence[Quantities]) -> Quantities:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _QUANTITY_FIELDS))


_QUANTITY_FIELDS = ("lengths_mm", "position_mm", "alpha_deg", "phi_deg", "yaw_deg")


def observed_quantities(
    samples: Samples,
    d_mm: float,
    base_offset: Offset | None = None,
    platform_offset: Offset | None = None,
    rigid_end_mm: float = 0.0,
) -> Quantities:
    """What the motion capture says: T = T_base^-1 T_platform, per DESIGN.md; the yaw by
    swing-twist decomposition about the base normal. With ``rigid_end_mm`` the lengths are
    the chords of the bending middles (``kinematics.observed_from_relative``)."""
    from hsa_cli import kinematics

    obs = kinematics.observed_from_poses(
        samples.base_position_mm,
        samples.base_quat_xyzw,
        samples.platform_position_mm,
        samples.platform_quat_xyzw,
        d_mm,
        base_offset=base_offset,
        platform_offset=platform_offset,
        rigid_end_mm=rigid_end_mm,
    )
    yaw_deg = (
        np.full(len(obs.alpha_rad), np.nan) if obs.yaw_rad is None else np.degrees(obs.yaw_rad)
    )  # observed_from_poses always has the yaw
    return Quantities(
        np.asarray(obs.lengths_mm),
        np.asarray(obs.position_mm),
        np.degrees(obs.alpha_rad),
        np.degrees(obs.phi_rad),
        yaw_deg,
    )


def predicted_quantities(
    theta_deg: np.ndarray,
    model: Model,
    *,
    tau_s: float | None = None,
    time_s: np.ndarray | None = None,
    segment: np.ndarray | None = None,
    series: np.ndarray | None = None,
) -> Quantities:
    """What the model predicts from the servo angles theta_deg (N, 4):
    ``prediction.model_pose`` (twist-aware when the model has a twist law or rigid ends).

    With creep (``tau_s`` > 0 s, and the samples' ``time_s`` (N,) s and ``segment`` (N,)
    recording index) the samples of time series (``series`` (N,) bool, default all) are
    predicted through the first-order lag (``prediction.model_pose_series``, per segment);
    the others (settled sweep states) statically."""
    from hsa_cli import prediction

    if tau_s is not None and tau_s > 0 and time_s is not None:
        th = np.atleast_2d(np.asarray(theta_deg, dtype=float))
        n = th.shape[0]
        sel = np.ones(n, bool) if series is None else np.asarray(series, bool)
        seg = np.zeros(n, np.int64) if segment is None else np.asarray(segment)
        L, pos = np.empty((n, 4)), np.empty((n, 3))
        alpha, phi, yaw = np.empty(n), np.empty(n), np.empty(n)
        for mask, pe in (
            (
                sel,
                prediction.model_pose_series(
                    np.asarray(time_s)[sel], th[sel], model, segment=seg[sel], tau_s=tau_s
                )
                if sel.any()
                else None,
            ),
            (
                ~sel,
                prediction.model_pose(th[~sel], model, rotation=False) if (~sel).any() else None,
            ),
        ):
            if pe is None:
                continue
            L[mask], pos[mask] = pe.lengths_mm, pe.position_mm
            alpha[mask], phi[mask] = np.degrees(pe.alpha_rad), np.degrees(pe.phi_rad)
            yaw[mask] = np.degrees(np.broadcast_to(pe.yaw_rad, pe.alpha_rad.shape))
        return Quantities(L, pos, alpha, phi, yaw)
    pe = prediction.model_pose(theta_deg, model, rotation=False)
    return Quantities(
        np.asarray(pe.lengths_mm),
        np.asarray(pe.position_mm),
        np.degrees(pe.alpha_rad),
        np.degrees(pe.phi_rad),
        np.degrees(np.broadcast_to(pe.yaw_rad, pe.alpha_rad.shape)),
    )


def extrapolating(theta_deg: np.ndarray, model: Model) -> np.ndarray | None:
    """(N,) bool: samples outside the model's fitted range; None when it has no range."""
    if not model.has_range:
        return None
    from hsa_cli import prediction

    return np.asarray(prediction.extrapolating(theta_deg, model), dtype=bool).reshape(-1)


def model_name(model: Model) -> str:
    """The name shown for a model in tables, JSON and figures: its file's name
    (``model.toml``), ``uncoupled`` for the rig's baseline, or its label when it has no
    file (``<built-in model.toml>``)."""
    src = str(model.source)
    if src == "<uncoupled>":
        return "uncoupled"
    if src.startswith("<"):
        return src
    return PurePath(src).name


def wrapped_deg(x_deg: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-180, 180] degrees."""
    x = np.asarray(x_deg, dtype=float)
    return 180.0 - np.mod(180.0 - x, 360.0)


@dataclass(frozen=True)
class Errors:
    """Per-sample errors, estimated - observed.

    length_mm (N, 4); position_mm (N,) distance; alpha_deg (N,); phi_deg (N,) wrapped, NaN
    where not evaluated; phi_valid (N,) bool (observed alpha > threshold); yaw_deg (N,)
    wrapped; pct_per_mm = 100 / the model's rest length, so that ``position_pct`` (N,), the
    distance in % of the rest length, is computed when asked for, not stored.
    """

    length_mm: np.ndarray
    position_mm: np.ndarray
    alpha_deg: np.ndarray
    phi_deg: np.ndarray
    phi_valid: np.ndarray
    yaw_deg: np.ndarray
    pct_per_mm: float

    @property
    def position_pct(self) -> np.ndarray:
        """(N,) position error in % of the model's rest length (a new array)."""
        return self.position_mm * self.pct_per_mm

    def take(self, index: np.ndarray | slice) -> Errors:
        return Errors(
            self.length_mm[index],
            self.position_mm[index],
            self.alpha_deg[index],
            self.phi_deg[index],
            self.phi_valid[index],
            self.yaw_deg[index],
            self.pct_per_mm,
        )

    @classmethod
    def empty(cls, n: int, pct_per_mm: float, phi_valid: np.ndarray) -> Errors:
        """Room for n samples (filled block by block); ``phi_valid`` (n,) may be shared."""
        e = np.empty
        return cls(e((n, 4)), e(n), e(n), e(n), phi_valid, e(n), pct_per_mm)

    def put(self, index: slice, e: Errors) -> None:
        """Write the errors ``e`` into the rows ``index`` (phi_valid included)."""
        self.length_mm[index] = e.length_mm
        self.position_mm[index] = e.position_mm
        self.alpha_deg[index] = e.alpha_deg
        self.phi_deg[index] = e.phi_deg
        self.phi_valid[index] = e.phi_valid
        self.yaw_deg[index] = e.yaw_deg


def errors_of(
    predicted: Quantities,
    observed: Quantities,
    rest_length_mm: float,
    phi_min_alpha_deg: float = DEFAULT_PHI_MIN_ALPHA_DEG,
) -> Errors:
    """Per-sample errors of one model's prediction against the observation."""
    if not rest_length_mm > 0:
        raise InputError(f"rest length {rest_length_mm} mm, expected a positive length")
    dist = np.linalg.norm(predicted.position_mm - observed.position_mm, axis=1)
    valid = observed.alpha_deg > float(phi_min_alpha_deg)
    phi = np.where(valid, wrapped_deg(predicted.phi_deg - observed.phi_deg), np.nan)
    return Errors(
        predicted.lengths_mm - observed.lengths_mm,
        dist,
        predicted.alpha_deg - observed.alpha_deg,
        phi,
        valid,
        wrapped_deg(predicted.yaw_deg - observed.yaw_deg),
        100.0 / rest_length_mm,
    )


@dataclass(frozen=True)
class ModelReport:
    """Statistics of one model's errors over a set of samples."""

    length_error_mm: Stats  # pooled over the four HSAs
    length_error_by_hsa_mm: dict[str, Stats]
    position_error_mm: Stats
    position_error_pct: Stats
    alpha_error_deg: Stats
    phi_error_deg: Stats
    n_samples: int
    n_phi_excluded: int  # samples with observed alpha <= threshold
    yaw_error_deg: Stats

    def as_dict(self) -> dict:
        """The JSON model object of ``hsa evaluate --json`` (issue 8), plus additions:
        per-HSA length statistics, the number of samples left out of phi, yaw statistics."""
        return {
            "length_error_mm": self.length_error_mm.as_dict(),
            "position_error_mm": self.position_error_mm.as_dict(),
            "position_error_pct": self.position_error_pct.as_dict(),
            "alpha_error_deg": self.alpha_error_deg.as_dict(),
            "phi_error_deg": self.phi_error_deg.as_dict(),
            "yaw_error_deg": self.yaw_error_deg.as_dict(),
            "n_samples": self.n_samples,
            "length_error_by_hsa_mm": {
                k: v.as_dict() for k, v in self.length_error_by_hsa_mm.items()
            },
            "n_phi_excluded": self.n_phi_excluded,
        }


def report_of(errors: Errors) -> ModelReport:
    """Statistics of per-sample errors (all samples; phi over its valid samples)."""
    n = int(errors.position_mm.size)
    n_phi = int(np.count_nonzero(errors.phi_valid))
    return ModelReport(
        length_error_mm=stats_of(errors.length_mm),
        length_error_by_hsa_mm={
            name: stats_of(errors.length_mm[:, j]) for j, name in enumerate(HSA_NAMES)
        },
        position_error_mm=stats_of(errors.position_mm),
        position_error_pct=stats_of(errors.position_pct),
        alpha_error_deg=stats_of(errors.alpha_deg),
        phi_error_deg=stats_of(errors.phi_deg[errors.phi_valid]),
        n_samples=n,
        n_phi_excluded=n - n_phi,
        yaw_error_deg=stats_of(errors.yaw_deg),
    )


@dataclass(frozen=True)
class RangeReport:
    """A model's statistics split by its fitted range: ``within`` and ``outside`` are None
    (and the counts 0) when the model file has no ``[range]``."""

    known: bool
    n_within: int
    n_outside: int
    within: ModelReport | None
    outside: ModelReport | None

    def as_dict(self) -> dict:
        """``{"known", "n_within", "n_outside", "within": R, "outside": R}``; R has the
        statistics of ``ModelReport.as_dict`` without the per-HSA ones (null when the range
        is unknown or no sample falls on that side)."""

        def part(r: ModelReport | None, n: int) -> dict | None:
            if r is None or n == 0:
                return None
            d = r.as_dict()
            d.pop("length_error_by_hsa_mm")
            return d

        return {
            "known": self.known,
            "n_within": self.n_within if self.known else None,
            "n_outside": self.n_outside if self.known else None,
            "within": part(self.within, self.n_within),
            "outside": part(self.outside, self.n_outside),
        }


def range_report_of(errors: Errors, outside: np.ndarray | None) -> RangeReport:
    """Split ``errors`` by the (N,) bool mask of samples outside the fitted range."""
    if outside is None:
        return RangeReport(False, 0, 0, None, None)
    out = np.asarray(outside, dtype=bool)
    n_out = int(np.count_nonzero(out))
    return RangeReport(
        True,
        int(out.size - n_out),
        n_out,
        report_of(errors.take(~out)),
        report_of(errors.take(out)),
    )


# ---------------------------------------------------------------------------------------
# Grouping and the whole evaluation


def speed_label(speed_rpm: float) -> str:
    """Group key of a servo speed: '0.15', '1', '30'; 'unknown' for NaN."""
    return UNKNOWN_SPEED if not math.isfinite(speed_rpm) else f"{speed_rpm:g}"


def speed_groups(speed_rpm: np.ndarray) -> dict[str, np.ndarray]:
    """Sample indices per speed, slowest first (unknown last): label -> (k,) int indices."""
    s = np.asarray(speed_rpm, dtype=float)
    out: dict[str, np.ndarray] = {}
    finite = np.isfinite(s)
    for v in np.unique(s[finite]):
        out[speed_label(float(v))] = np.flatnonzero(s == v)
    if not finite.all():
        out[UNKNOWN_SPEED] = np.flatnonzero(~finite)
    return out


def check_geometry(model: Model, rig_spacing_mm: float, tol_mm: float = 1e-6) -> None:
    """Refuse a model made for another platform (different HSA spacing than the rig's)."""
    if abs(model.hsa_spacing_mm - rig_spacing_mm) > tol_mm:
        raise InputError(
            f"{model.source}: model is for hsa_spacing_mm = {model.hsa_spacing_mm:g}, the rig "
            f"has {rig_spacing_mm:g}; expected a model fitted on this rig's geometry"
        )


@dataclass
class Evaluation:
    """Everything ``hsa evaluate`` reports: per model role (``model``, ``baseline``,
    ``compare_1``, ...) its per-sample errors, name (file name) and the samples outside its
    fitted range (None: no range known); per sample its recording and speed
    (:class:`SampleRows`). What else is kept depends on :func:`evaluate`'s ``keep``: with
    "rows" each sample's time and servo angles, with "all" also what was observed and each
    model's prediction (``observed`` None and ``predicted`` empty otherwise), and for a
    model with rigid ends the observed lengths of its bending middles."""

    samples: SampleRows
    observed: Quantities | None
    predicted: dict[str, Quantities]
    errors: dict[str, Errors]
    rest_length_mm: dict[str, float]
    phi_min_alpha_deg: float
    counts: dict[str, int] = field(default_factory=dict)
    names: dict[str, str] = field(default_factory=dict)
    outside_range: dict[str, np.ndarray | None] = field(default_factory=dict)
    info: dict[str, dict] = field(default_factory=dict)
    observed_by_model: dict[str, Quantities] = field(default_factory=dict)

    def name_of(self, role: str) -> str:
        """The model's file name for a role (the role itself when unknown)."""
        return self.names.get(role, role)

    def observed_for(self, role: str) -> Quantities:
        """What was observed, with the lengths as that model defines them (rigid ends)."""
        q = self.observed_by_model.get(role, self.observed)
        if q is None:
            raise ValueError("the observed quantities were not kept (evaluate with keep='all')")
        return q

    def reports(self, index: np.ndarray | None = None) -> dict[str, ModelReport]:
        """Statistics per model over all samples, or over the selected ones."""
        return {
            name: report_of(e if index is None else e.take(index))
            for name, e in self.errors.items()
        }

    def range_reports(self, index: np.ndarray | None = None) -> dict[str, RangeReport]:
        """Per model, the statistics within and outside its fitted range."""
        out: dict[str, RangeReport] = {}
        for role, e in self.errors.items():
            mask = self.outside_range.get(role)
            if index is not None:
                e = e.take(index)
                mask = None if mask is None else mask[index]
            out[role] = range_report_of(e, mask)
        return out

    def _models_dict(self, index: np.ndarray | None = None) -> dict[str, dict]:
        ranges = self.range_reports(index)
        return {
            role: {
                "name": self.name_of(role),
                **self.info.get(role, {}),
                **r.as_dict(),
                "fitted_range": ranges[role].as_dict(),
            }
            for role, r in self.reports(index).items()
        }

    def as_dict(self, by_speed: bool = False) -> dict:
        """The ``--json`` object: {"models": {ROLE: M}, "by_speed": {SPEED: {"speed_rpm",
        "n_samples", "models": {ROLE: M}}}}; by_speed is {} unless requested. Each M has
        the model's "name", "source", "structure", "twist", the statistics of
        ``ModelReport.as_dict`` and "fitted_range" (``RangeReport.as_dict``)."""
        overall = self._models_dict()
        groups: dict[str, dict] = {}
        if by_speed:
            n = len(self.samples)
            for label, idx in speed_groups(self.samples.speed_rpm).items():
                groups[label] = {
                    "speed_rpm": None if label == UNKNOWN_SPEED else float(label),
                    "n_samples": int(idx.size),
                    # One speed only (the usual single run): the same numbers, computed once.
                    "models": overall if idx.size == n else self._models_dict(idx),
                }
        return {"models": overall, "by_speed": groups}


def evaluate(
    samples: Samples,
    models: Mapping[str, Model],
    d_mm: float,
    base_offset: Offset | None = None,
    platform_offset: Offset | None = None,
    phi_min_alpha_deg: float = DEFAULT_PHI_MIN_ALPHA_DEG,
    names: Mapping[str, str] | None = None,
    creep_tau_s: Mapping[str, float | None] | None = None,
    series: np.ndarray | None = None,
    keep: str = "all",
) -> Evaluation:
    """Observe the samples once, predict with every model, and compute their errors.

    ``models``: role -> model; ``names``: role -> the name shown (default ``model_name``).
    A model with rigid ends is compared with the observed chords of the bending middles
    (the lengths it predicts); position, alpha, phi and yaw are observed once for all.
    ``creep_tau_s``: role -> the creep time constant applied to that model's predictions
    (s; None or absent: none) on the samples that are time series (``series`` (N,) bool,
    default all), each recording (``samples.source``) starting settled.

    ``keep`` (``KEEP_LEVELS``): what the result holds per sample besides the errors and
    the fitted-range masks, "stats" nothing more (what the statistics need), "rows" each
    sample's time and servo angles (``error_columns``), "all" also the observed and
    predicted quantities (the figures). The work goes in blocks of ``EVAL_BLOCK`` samples
    (a creep model's time series whole: its lag runs through the series), so that beside
    the samples only what is kept grows with their number.
    """
    if keep not in KEEP_LEVELS:
        raise ValueError(f"keep={keep!r}, expected one of {', '.join(KEEP_LEVELS)}")
    n = len(samples)
    if n == 0:
        raise InputError("no samples to evaluate")
    if not math.isfinite(phi_min_alpha_deg) or phi_min_alpha_deg < 0:
        raise InputError(f"phi threshold {phi_min_alpha_deg} deg, expected >= 0 degrees")
    for m in models.values():
        if not m.rest_length_mm > 0:
            raise InputError(f"rest length {m.rest_length_mm} mm, expected a positive length")
    taus = dict(creep_tau_s or {})
    ends = {role: float(m.rigid_end_mm) for role, m in models.items()}
    # Predictions through the creep lag need the whole series at once (one call, as before).
    sel = np.ones(n, bool) if series is None else np.asarray(series, bool)
    whole = {
        role: predicted_quantities(
            samples.theta_deg,
            m,
            tau_s=taus.get(role),
            time_s=samples.time_s,
            segment=samples.source,
            series=series,
        )
        for role, m in models.items()
        if (taus.get(role) or 0) > 0 and sel.any()
    }
    phi_valid = np.empty(n, bool)  # the observed alpha's: one mask for every model
    errors = {
        role: Errors.empty(n, 100.0 / m.rest_length_mm, phi_valid) for role, m in models.items()
    }
    outside = {role: np.empty(n, bool) if m.has_range else None for role, m in models.items()}
    everything = keep == "all"
    observed_by_end = {a: Quantities.empty(n) for a in {0.0, *ends.values()}} if everything else {}
    predicted = (
        {role: whole[role] if role in whole else Quantities.empty(n) for role in models}
        if everything
        else {}
    )
    for i0 in range(0, n, EVAL_BLOCK):
        sl = slice(i0, min(n, i0 + EVAL_BLOCK))
        block = samples.take(sl)  # views
        obs = {0.0: observed_quantities(block, d_mm, base_offset, platform_offset)}
        for a in sorted(set(ends.values()) - {0.0}):
            obs[a] = observed_quantities(block, d_mm, base_offset, platform_offset, rigid_end_mm=a)
        for role, m in models.items():
            pred = (
                whole[role].take(sl) if role in whole else predicted_quantities(block.theta_deg, m)
            )
            errors[role].put(
                sl, errors_of(pred, obs[ends[role]], m.rest_length_mm, phi_min_alpha_deg)
            )
            mask = outside[role]
            if mask is not None:
                mask[sl] = extrapolating(block.theta_deg, m)
            if everything and role not in whole:
                predicted[role].put(sl, pred)
        for a, q in observed_by_end.items():
            q.put(sl, obs[a])
    whole.clear()
    shown = {role: (names or {}).get(role) or model_name(m) for role, m in models.items()}
    info = {
        role: {
            "source": str(m.source),
            "structure": m.structure,
            "twist": m.has_twist,
            "rigid_end_mm": float(m.rigid_end_mm),
            "creep_tau_s": taus.get(role) if (taus.get(role) or 0) > 0 else None,
        }
        for role, m in models.items()
    }
    return Evaluation(
        SampleRows.of(samples, keep),
        observed_by_end.get(0.0),
        predicted,
        errors,
        {name: m.rest_length_mm for name, m in models.items()},
        float(phi_min_alpha_deg),
        names=shown,
        outside_range=outside,
        info=info,
        observed_by_model={r: observed_by_end[a] for r, a in ends.items() if a and everything},
    )


def concat_evaluations(parts: list[Evaluation]) -> Evaluation:
    """One evaluation of the samples of ``parts`` (evaluations of consecutive recordings
    with the same models, thresholds and ``keep``), in order.

    The parts are emptied as they are joined (each role's arrays released once copied), so
    that joining needs little more than the result: do not use them afterwards.
    """
    if not parts:
        raise InputError("no samples to evaluate")
    first = parts[0]
    if len(parts) == 1:
        return first
    roles = list(first.errors)
    if any(list(p.errors) != roles for p in parts):
        raise ValueError("evaluations of different models cannot be joined")
    rows = SampleRows.concat([p.samples for p in parts])
    errors: dict[str, Errors] = {}
    outside: dict[str, np.ndarray | None] = {}
    phi_valid = np.concatenate([p.errors[roles[0]].phi_valid for p in parts])
    for role in roles:
        es = [p.errors.pop(role) for p in parts]
        errors[role] = Errors(
            np.concatenate([e.length_mm for e in es]),
            np.concatenate([e.position_mm for e in es]),
            np.concatenate([e.alpha_deg for e in es]),
            np.concatenate([e.phi_deg for e in es]),
            phi_valid,
            np.concatenate([e.yaw_deg for e in es]),
            es[0].pct_per_mm,
        )
        del es
        masks = [m for p in parts if (m := p.outside_range.pop(role, None)) is not None]
        outside[role] = np.concatenate(masks) if len(masks) == len(parts) else None
    predicted: dict[str, Quantities] = {}
    if all(p.predicted for p in parts):
        for role in roles:
            predicted[role] = Quantities.concat([p.predicted.pop(role) for p in parts])
    observed = None
    kept = [p.observed for p in parts if p.observed is not None]
    if len(kept) == len(parts):
        observed = Quantities.concat(kept)
        for p in parts:
            p.observed = None
    del kept
    by_model: dict[str, Quantities] = {}
    by_end: dict[float, Quantities] = {}  # models with the same rigid ends share theirs
    if all(p.observed_by_model for p in parts):
        for role in first.observed_by_model:
            a = float(first.info.get(role, {}).get("rigid_end_mm", role))
            if a not in by_end:
                by_end[a] = Quantities.concat([p.observed_by_model[role] for p in parts])
            by_model[role] = by_end[a]
        for p in parts:
            p.observed_by_model = {}
    return Evaluation(
        rows,
        observed,
        predicted,
        errors,
        dict(first.rest_length_mm),
        first.phi_min_alpha_deg,
        counts=dict(first.counts),
        names=dict(first.names),
        outside_range=outside,
        info=dict(first.info),
        observed_by_model=by_model,
    )


def error_columns(
    evaluation: Evaluation, rows: slice | None = None
) -> tuple[list[str], np.ndarray]:
    """Per-sample table for ``--csv``: header names and an (N, C) float array (of the
    samples ``rows`` only, when given: the CSV is written block by block). Needs the
    samples' times and angles (``evaluate(..., keep="rows")`` or "all").

    Columns: source, time_s, speed_rpm, theta_A..D_deg, then per model role NAME:
    NAME_length_A..D_error_mm, NAME_position_error_mm, NAME_position_error_pct,
    NAME_alpha_error_deg, NAME_phi_error_deg (NaN where phi was not evaluated),
    NAME_yaw_error_deg, NAME_extrapolating (1 outside the model's fitted range, 0 within,
    NaN when the model has no range).
    """
    sl = slice(None) if rows is None else rows
    s = evaluation.samples.take(sl)
    names = ["source", "time_s", "speed_rpm"] + [f"theta_{h}_deg" for h in HSA_NAMES]
    cols = [s.source.astype(float)[:, None], s.time_s[:, None], s.speed_rpm[:, None], s.theta_deg]
    n = cols[0].shape[0]
    for name, e in evaluation.errors.items():
        names += [f"{name}_length_{h}_error_mm" for h in HSA_NAMES]
        names += [
            f"{name}_position_error_mm",
            f"{name}_position_error_pct",
            f"{name}_alpha_error_deg",
            f"{name}_phi_error_deg",
            f"{name}_yaw_error_deg",
            f"{name}_extrapolating",
        ]
        mask = evaluation.outside_range.get(name)
        extra = np.full(n, np.nan) if mask is None else mask[sl].astype(float)
        position_mm = e.position_mm[sl]
        cols += [
            e.length_mm[sl],
            position_mm[:, None],
            (position_mm * e.pct_per_mm)[:, None],
            e.alpha_deg[sl, None],
            e.phi_deg[sl, None],
            e.yaw_deg[sl, None],
            extra[:, None],
        ]
    return names, np.hstack(cols)
