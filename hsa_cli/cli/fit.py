"""`hsa fit`: the coupling model from sweep recordings, and `hsa fit hsa-length` (the
single-HSA characterisation from an Instron force-displacement CSV).

Two forms share the name: ``hsa fit REC.mcap...`` (recordings) and ``hsa fit hsa-length
CSV``. ``fit`` is a command group whose first argument selects ``hsa-length`` only when it is
literally that word; anything else (a path, an option) goes to the ``recordings`` command,
which can also be named explicitly (``hsa fit recordings REC.mcap``). A recording file that
is itself called ``hsa-length`` is reached as ``./hsa-length``.
"""

from __future__ import annotations

import csv
import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table
from typer.core import TyperGroup

from hsa_cli import __version__, fitting
from hsa_cli.cli.common import ConfigOpt, ForceOpt, JsonOpt, console, err_console, print_json
from hsa_cli.errors import ConfigError, FitError, InputError, RecordingError
from hsa_cli.files import check_new_output, write_text
from hsa_cli.model import HSA_NAMES, Model, Rig, load_rig

DEFAULT_COMMAND = "recordings"


class FitGroup(TyperGroup):
    """Routes ``hsa fit ARGS`` to the ``recordings`` command unless ARGS starts with a
    sub-command name (``hsa-length``, ``recordings``) or asks for help."""

    def parse_args(self, ctx: typer.Context, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            args = [DEFAULT_COMMAND, *args]
        return super().parse_args(ctx, args)

    def list_commands(self, ctx: typer.Context) -> list[str]:
        return list(self.commands)


fit_app = typer.Typer(
    cls=FitGroup,
    name="fit",
    help="Fit the coupling L = beta0 theta + beta1 from sweep recordings "
    "(`hsa fit REC.mcap... \\[OPTIONS]`, the same as `hsa fit recordings ...`), or the "
    "single-HSA alpha0/alpha1 from an Instron CSV (`hsa fit hsa-length CSV`).",
    no_args_is_help=True,
    add_completion=False,
)


def register(app: typer.Typer) -> None:
    app.add_typer(fit_app, name="fit")


# ---------------------------------------------------------------------------------------
# Helpers


def _fmt(x: float, digits: int = 4) -> str:
    return "nan" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------
# hsa fit hsa-length

X_COLUMNS = ("displacement_mm", "length_mm")


def read_instron_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(angle_deg, x_mm, force_N, x column name) from an Instron CSV.

    Columns: ``angle_deg``, ``force_N`` and exactly one of ``displacement_mm`` /
    ``length_mm``; other columns are ignored; rows of one angle in test order.
    """
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            reader.fieldnames = header
            xs = [c for c in X_COLUMNS if c in header]
            missing = [c for c in ("angle_deg", "force_N") if c not in header]
            if missing or len(xs) != 1:
                what = (f"missing column(s) {', '.join(missing)}" if missing else
                        "both displacement_mm and length_mm" if xs else
                        "no displacement_mm or length_mm column")
                raise InputError(f"{path}: {what} (expected columns angle_deg, "
                                 "displacement_mm or length_mm, force_N)")
            cols = ("angle_deg", xs[0], "force_N")
            rows = []
            for line_no, row in enumerate(reader, start=2):
                vals = []
                for c in cols:
                    cell = (row.get(c) or "").strip()
                    try:
                        v = float(cell)
                    except ValueError:
                        raise InputError(f"{path}: row {line_no}, column {c}: {cell!r} is not "
                                         "a number") from None
                    if not math.isfinite(v):
                        raise InputError(f"{path}: row {line_no}, column {c}: {cell!r}, "
                                         "expected a finite number")
                    vals.append(v)
                rows.append(vals)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text CSV file (expected UTF-8 text)") from None
    except csv.Error as exc:
        raise InputError(f"{path}: malformed CSV ({exc})") from None
    if not rows:
        raise InputError(f"{path}: no data rows (expected force-displacement samples)")
    arr = np.array(rows)
    return arr[:, 0], arr[:, 1], arr[:, 2], xs[0]


@fit_app.command("hsa-length")
def hsa_length(
    csv_path: Annotated[Path, typer.Argument(
        metavar="INSTRON.csv", show_default=False,
        help="Force-displacement CSV: columns angle_deg, displacement_mm (or length_mm), "
        "force_N; one block of rows per servo angle, in test order.")],
    json_out: JsonOpt = False,
) -> None:
    """Single-HSA characterisation: zero-force length per servo angle, then alpha0, alpha1, R^2.

    The zero-force point is interpolated linearly where the force changes sign.

    The paper found alpha0 = 0.124 mm/deg, alpha1 = 0.119 mm, R^2 = 0.99.
    """
    if not csv_path.is_file():
        raise InputError(f"{csv_path}: no such file (expected an Instron force-displacement "
                         "CSV)")
    angle, x, force, xcol = read_instron_csv(csv_path)
    try:
        res = fitting.fit_hsa_length(angle, x, force)
    except FitError as exc:
        raise FitError(f"{csv_path}: {exc}") from None
    points = [{"angle_deg": float(a), "zero_force_mm": float(z), "n_crossings": int(n),
               "fitted_mm": float(z + r), "residual_mm": float(r)}
              for a, z, n, r in zip(res.angle_deg, res.zero_force_mm, res.n_crossings,
                                    res.residual_mm, strict=True)]
    if json_out:
        print_json({"input": str(csv_path), "x_column": xcol, "n_samples": int(angle.size),
                    "alpha0_mm_per_deg": res.alpha0_mm_per_deg, "alpha1_mm": res.alpha1_mm,
                    "r2": res.r2, "points": points})
        return
    t = Table(title=f"zero-force {xcol.removesuffix('_mm')} per servo angle ({csv_path.name})")
    for col in ("angle deg", "zero-force mm", "crossings", "fitted mm", "residual mm"):
        t.add_column(col, justify="right")
    for p in points:
        t.add_row(f"{p['angle_deg']:g}", _fmt(p["zero_force_mm"]), str(p["n_crossings"]),
                  _fmt(p["fitted_mm"]), _fmt(p["residual_mm"]))
    console.print(t)
    console.print(f"alpha0 = {res.alpha0_mm_per_deg:.5f} mm/deg   alpha1 = {res.alpha1_mm:.4f} "
                  f"mm   R^2 = {_fmt(res.r2, 5)}   ({angle.size} samples, "
                  f"{res.angle_deg.size} angles)")
    console.print("[dim]Put alpha0/alpha1 in rig.toml \\[hsa] to use them as the uncoupled "
                  "baseline.[/dim]")


# ---------------------------------------------------------------------------------------
# hsa fit REC.mcap... : gathering states


def rig_fingerprint(rig: Rig) -> dict[str, Any]:
    """What must agree between recordings fitted together: geometry, calibration, bodies
    and offsets (comments, sources and safety windows may differ)."""
    return {
        "geometry.hsa_spacing_mm": rig.hsa_spacing_mm,
        **{f"servos.{s.name}.channel": s.channel for s in rig.servos},
        **{f"servos.{s.name}.pulse_at_0deg_us": s.pulse_at_0deg_us for s in rig.servos},
        **{f"servos.{s.name}.us_per_deg": s.us_per_deg for s in rig.servos},
        "mocap.base_body": rig.base_body,
        "mocap.platform_body": rig.platform_body,
        "mocap.base_offset.position_mm": tuple(rig.base_offset.position_mm.tolist()),
        "mocap.base_offset.quat_xyzw": tuple(np.round(rig.base_offset.quat_xyzw, 9).tolist()),
        "mocap.platform_offset.position_mm": tuple(rig.platform_offset.position_mm.tolist()),
        "mocap.platform_offset.quat_xyzw": tuple(
            np.round(rig.platform_offset.quat_xyzw, 9).tolist()),
    }


@dataclass
class StateCounts:
    """How many sweep-state records were seen and why some were left out."""

    records: int = 0  # sweep-state messages in all files
    duplicates_replaced: int = 0  # earlier records of an index re-recorded later
    unique: int = 0
    not_settled: int = 0  # status timeout / bad
    low_tracking: int = 0  # valid_fraction below the threshold or no pose
    used: int = 0
    by_status: dict[str, int] = field(default_factory=dict)
    # The sweep's grid size from the recordings' metadata (sweep_states_planned +
    # sweep_states_skipped of each piece); None when no file says (hsa import csv, old files).
    planned: int | None = None

    @property
    def missing(self) -> int | None:
        """Planned states no given file recorded (an interrupted sweep not resumed)."""
        return None if self.planned is None else max(self.planned - self.unique, 0)

    def as_dict(self) -> dict[str, Any]:
        return {"records": self.records, "duplicates_replaced": self.duplicates_replaced,
                "unique": self.unique, "not_settled": self.not_settled,
                "low_tracking": self.low_tracking, "used": self.used,
                "by_status": dict(self.by_status), "planned": self.planned,
                "missing": self.missing}


@dataclass
class SweepData:
    """The usable states, in index order: theta (N, 4) deg, observed lengths (N, 4) mm and
    platform positions (N, 3) mm in frame B."""

    index: np.ndarray
    theta_deg: np.ndarray
    lengths_mm: np.ndarray
    position_mm: np.ndarray
    counts: StateCounts
    rig: Rig
    rig_origin: str
    inputs: list[dict[str, Any]]
    rotation: np.ndarray | None = None  # (N, 3, 3) rotation of P in B

    def observations(self) -> fitting.SweepObservations:
        """The states as the fit's candidates need them (lengths for any rigid end)."""
        rot = self.rotation if self.rotation is not None else np.tile(np.eye(3),
                                                                      (len(self.index), 1, 1))
        return fitting.SweepObservations(self.theta_deg, rot, self.position_mm, self.rig.d_mm,
                                         tuple(self.rig.handedness))


def _rig_of(path: Path, rec: Any, config: Path | None) -> tuple[Rig, str]:
    text = rec.rig_toml
    if text:
        label = f"{path} (attached rig.toml)"
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise RecordingError(f"{label}: not valid TOML ({exc})") from None
        try:
            return Rig.from_dict(data, label, text), label
        except ConfigError as exc:
            raise RecordingError(str(exc)) from None
    rig = load_rig(config)
    return rig, f"{rig.source} (--config; {path} has no attached rig.toml)"


def _check_same_rig(rigs: list[tuple[Path, Rig]]) -> None:
    first_path, first = rigs[0]
    want = rig_fingerprint(first)
    for path, rig in rigs[1:]:
        got = rig_fingerprint(rig)
        diff = [k for k in want if want[k] != got[k]]
        if diff:
            k = diff[0]
            raise FitError(f"mixed rigs: {first_path} and {path} were made with different rig "
                           f"configurations ({k} = {want[k]} vs {got[k]}"
                           f"{f', and {len(diff) - 1} more key(s)' if len(diff) > 1 else ''});"
                           " expected recordings of one rig, fit them separately")


def _vec(d: Any, key: str, n: int) -> np.ndarray:
    v = d.get(key) if isinstance(d, dict) else None
    if not isinstance(v, list) or len(v) != n:
        return np.full(n, np.nan)
    return np.array([np.nan if x is None else float(x) for x in v])


def _summary_pose(state: dict[str, Any], body: str) -> tuple[np.ndarray, np.ndarray, float]:
    d = state.get(body) or {}
    vf = d.get("valid_fraction") if isinstance(d, dict) else None
    return (_vec(d, "position_m", 3), _vec(d, "quat_xyzw", 4),
            float(vf) if isinstance(vf, int | float) else 0.0)


def _meta_int(meta: dict[str, Any], key: str) -> int | None:
    raw = meta.get(key)
    try:
        v = int(str(raw))
    except (TypeError, ValueError):
        return None
    return v if v >= 0 else None


def planned_states(meta: dict[str, Any]) -> int | None:
    """The number of states of the whole sweep grid a recording belongs to, from its
    metadata: ``sweep_states_planned`` (this piece's plan) + ``sweep_states_skipped`` (the
    states a ``--resume`` skipped because earlier pieces had them); None if not a sweep's."""
    planned = _meta_int(meta, "sweep_states_planned")
    if planned is None:
        return None
    return planned + (_meta_int(meta, "sweep_states_skipped") or 0)


def coverage_line(data: SweepData, paths: list[str]) -> str | None:
    """One line on how much of the planned sweep the fit saw (None if no file says)."""
    c = data.counts
    if c.planned is None:
        return None
    files = " ".join(paths)
    if c.missing:
        return (f"incomplete sweep: recorded {c.unique} of {c.planned} states "
                f"({c.missing} never recorded); if it was interrupted and resumed, give every "
                f"piece: hsa fit {files} RESUMED.mcap ...; to record the rest: hsa sweep ... "
                f"{' '.join(f'--resume {p}' for p in paths)} --out RESUMED.mcap")
    if len(paths) > 1:
        return (f"complete sweep: the {len(paths)} files together cover all {c.planned} "
                "planned states")
    return f"complete sweep: all {c.planned} planned states recorded"


def gather_states(paths: list[Path], config: Path | None, raw: bool,
                  min_valid_fraction: float) -> SweepData:
    """Read every recording, merge a resumed sweep by state index (the later file wins; a
    re-recorded index with other angles is an error), leave out and count states that are
    not settled or poorly tracked, and compute observed lengths/positions in frame B."""
    from hsa_cli import kinematics
    from hsa_cli.recording import read_recording

    rigs: list[tuple[Path, Rig]] = []
    origins: list[str] = []
    inputs: list[dict[str, Any]] = []
    merged: dict[int, tuple[dict[str, Any], int]] = {}  # index -> (state, file number)
    counts = StateCounts()
    recs = []
    empty: list[Path] = []
    for fi, path in enumerate(paths):
        if path.is_dir():
            raise InputError(f"{path}: is a folder (expected sweep recordings .mcap; give the "
                             f"files, e.g. {path}/*.mcap)")
        if not path.is_file():
            raise InputError(f"{path}: no such file (expected a sweep recording .mcap)")
        rec = read_recording(path)
        n_planned = planned_states(rec.metadata)
        if n_planned is not None:
            counts.planned = max(counts.planned or 0, n_planned)
        rig, origin = _rig_of(path, rec, config)
        rigs.append((path, rig))
        origins.append(origin)
        states = rec.sweep_states
        if not states and "sweep_grid" in rec.metadata and len(paths) > 1:
            # A sweep piece stopped before its first state (hsa sweep --resume ignores such
            # pieces too): nothing to merge, so leave it out and say so.
            empty.append(path)
            continue
        if not states:
            raise RecordingError(f"{path}: no sweep-state messages on /sweep/state (expected "
                                 "a recording made by `hsa sweep`, or by `hsa import csv` "
                                 "from a table with a state column)")
        inputs.append({"path": str(path), "abs_path": str(path.resolve()),
                       "sha256": sha256_file(path),
                       "sweep_states": len(states), "sweep_states_planned": n_planned})
        if getattr(rec, "recovered", None) is not None:  # a crashed sweep: say so
            inputs[-1]["recovered"] = rec.recovered.describe()
        recs.append(rec)
        for st in states:
            counts.records += 1
            idx = st.get("index")
            theta = _vec(st, "theta_deg", 4)
            if not isinstance(idx, int) or not np.all(np.isfinite(theta)):
                raise RecordingError(f"{path}: sweep state {repr(idx)[:40]} has no index or no "
                                     "finite "
                                     "theta_deg (expected an hsa.SweepState)")
            if idx in merged:
                old, old_fi = merged[idx]
                if not np.allclose(_vec(old, "theta_deg", 4), theta, atol=1e-6):
                    raise FitError(
                        f"state {idx} is at {_vec(old, 'theta_deg', 4).tolist()} deg in "
                        f"{paths[old_fi]} but at {theta.tolist()} deg in {path}: expected "
                        "the files of one (resumed) sweep over the same grid")
                counts.duplicates_replaced += 1
            merged[idx] = (st, fi)
    if empty and not recs:
        raise RecordingError(f"{', '.join(map(str, empty))}: no completed sweep state in any "
                             "of these sweep files (expected at least one piece with states)")
    for path in empty:
        err_console.print(escape(f"note: {path}: a sweep piece with no completed state (it "
                                 "stopped before its first one): left out"), soft_wrap=True)
    _check_same_rig(rigs)
    rig = rigs[0][1]
    origin = origins[0]
    if config is not None and origin.endswith("(attached rig.toml)"):
        # An explicit --config wins (the lab may have corrected offsets since the sweep), as
        # in `hsa evaluate` and `hsa export`; the attached rigs still had to agree above.
        attached = origin
        rig = load_rig(config)
        origin = f"{rig.source} (--config, overriding {attached})"
    counts.unique = len(merged)

    keep_idx, keep_theta, poses = [], [], []
    pose_cache: dict[tuple[int, str], Any] = {}
    for idx in sorted(merged):
        st, fi = merged[idx]
        status = str(st.get("status"))
        counts.by_status[status] = counts.by_status.get(status, 0) + 1
        if status != "settled":
            counts.not_settled += 1
            continue
        if raw:
            t0, t1 = st.get("t_settled_s"), st.get("t_end_s")
            if not (isinstance(t0, int | float) and isinstance(t1, int | float)):
                counts.low_tracking += 1
                continue
            got = []
            for body in (rig.base_body, rig.platform_body):
                key = (fi, body)
                if key not in pose_cache:
                    if body not in recs[fi].bodies():
                        raise RecordingError(
                            f"{paths[fi]}: no pose samples of rigid body '{body}' for --raw "
                            f"(found {', '.join(recs[fi].bodies()) or 'none'})")
                    pose_cache[key] = recs[fi].pose(body)
                pa = pose_cache[key]
                w = fitting.window_pose(pa.time_s, pa.position_m, pa.quat_xyzw,
                                        pa.tracking_valid, float(t0), float(t1))
                got.append((w.position_m, w.quat_xyzw, w.valid_fraction))
        else:
            got = [_summary_pose(st, "base"), _summary_pose(st, "platform")]
        finite = all(np.all(np.isfinite(p)) and np.all(np.isfinite(q)) for p, q, _ in got)
        if not finite or min(vf for _, _, vf in got) < min_valid_fraction:
            counts.low_tracking += 1
            continue
        keep_idx.append(idx)
        keep_theta.append(_vec(st, "theta_deg", 4))
        poses.append(got)
    counts.used = len(keep_idx)
    if not keep_idx:
        raise FitError(f"no usable states in {len(paths)} file(s): {counts.unique} state(s), "
                       f"{counts.not_settled} not settled, {counts.low_tracking} with tracking "
                       f"valid below {min_valid_fraction:g}; expected settled, tracked states")
    bp = np.array([g[0][0] for g in poses]) * 1000.0
    bq = np.array([g[0][1] for g in poses])
    pp = np.array([g[1][0] for g in poses]) * 1000.0
    pq = np.array([g[1][1] for g in poses])
    rot, pos = kinematics.relative_pose(bp, bq, pp, pq, rig.base_offset, rig.platform_offset)
    obs = kinematics.observed_from_relative(rot, pos, rig.d_mm)
    return SweepData(np.array(keep_idx), np.array(keep_theta), np.asarray(obs.lengths_mm),
                     np.asarray(obs.position_mm), counts, rig, origin, inputs, rot)


# ---------------------------------------------------------------------------------------
# hsa fit REC.mcap... : results, model file, report


def _fit_dict(res: fitting.FitResult) -> dict[str, Any]:
    return {"structure": res.structure, "n_params": res.n_params, "r2": res.r2.tolist(),
            "residual_mm": res.residuals.pooled(),
            "residual_per_hsa_mm": res.residuals.per_hsa(),
            "condition_number": res.condition_number,
            "beta0_mm_per_deg": res.beta0_mm_per_deg.tolist(),
            "beta1_mm": res.beta1_mm.tolist(), **res.extra}


def _toml_safe(value: Any) -> Any:
    """TOML has no null: drop None entries (NaN stays, TOML spells it nan)."""
    if isinstance(value, dict):
        return {k: _toml_safe(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_toml_safe(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# ---------------------------------------------------------------------------------------
# hsa fit REC.mcap... : twist, rigid ends and validation on other recordings

TWIST_MODES = ("auto", "on", "off")


@dataclass
class Validation:
    """Play (or other) recordings to judge candidates on: per-sample servo angles and the
    observed platform position (N, 3) mm and yaw (N,) deg in frame B, read by the same
    recording -> samples path as `hsa evaluate`."""

    names: list[str]
    theta_deg: np.ndarray
    position_mm: np.ndarray
    yaw_deg: np.ndarray
    source: np.ndarray  # (N,) index into names


def read_validation(paths: list[Path], rig: Rig) -> Validation:
    from hsa_cli import evaluation as ev
    from hsa_cli.cli import evaluate as ev_cli
    from hsa_cli.recording import read_recording

    files, _ = ev_cli.recording_paths(paths)
    parts = []
    for i, p in enumerate(files):
        rec = read_recording(p)
        reason = ev_cli.incomplete_reason(rec)
        if reason is not None:
            raise RecordingError(f"--validate {p}: {reason} (expected a completed recording "
                                 "to judge the models on)")
        parts.append(ev_cli.samples_from_recording(rec, rig, i)[0])
    samples = ev.Samples.concat(parts)
    q = ev.observed_quantities(samples, rig.d_mm, rig.base_offset, rig.platform_offset)
    return Validation([str(p) for p in files], np.asarray(samples.theta_deg),
                      np.asarray(q.position_mm), np.asarray(q.yaw_deg),
                      np.asarray(samples.source))


@dataclass
class Scored:
    """One candidate judged: mean position error (mm), mean |yaw error| (deg, None when
    judged on held-out sweep states, whose yaw is not predicted without twist)."""

    candidate: fitting.Candidate
    n_params: int
    position_mean_mm: float
    yaw_mean_deg: float | None
    per_recording_mm: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"structure": self.candidate.structure, "twist": self.candidate.twist,
                "rigid_end_mm": self.candidate.rigid_end_mm, "n_params": self.n_params,
                "position_mean_mm": self.position_mean_mm, "yaw_mean_deg": self.yaw_mean_deg,
                "position_mean_per_recording_mm": self.per_recording_mm}


@dataclass
class Selection:
    """How the written model was chosen: twist decision, rigid-end mode and curve, and the
    validation ranking (when --validate was given)."""

    twist_mode: str
    twist_on: bool
    twist_reason: str
    yaw_law: fitting.YawFit | None
    rigid_end_mode: str  # "fixed" or "auto"
    judged_on: str  # what the rigid-end curve / ranking was judged on
    curve: list[tuple[float, float]]  # (a mm, mean position error mm)
    ranking: list[Scored]
    chosen: fitting.Candidate
    why: str  # one line: why this candidate

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "twist": {"mode": self.twist_mode, "on": self.twist_on, "reason": self.twist_reason},
            "rigid_end": {"mode": self.rigid_end_mode, "mm": self.chosen.rigid_end_mm,
                          "judged_on": self.judged_on,
                          "curve_mm": [[a, e] for a, e in self.curve]},
            "selection": self.why,
        }
        if self.yaw_law is not None:
            out["twist"]["observed_yaw_law"] = self.yaw_law.as_dict()
        if self.ranking:
            out["validation"] = {"judged_on": self.judged_on,
                                 "ranking": [r.as_dict() for r in self.ranking]}
        return out


def _score_on_validation(fc: fitting.FittedCandidate, val: Validation) -> Scored:
    pos, yaw = fitting.pose_errors(fc.model, val.theta_deg, val.position_mm, val.yaw_deg)
    per = [float(pos[val.source == i].mean()) for i in range(len(val.names))
           if np.any(val.source == i)]
    return Scored(fc.candidate, fc.fit.n_params, float(pos.mean()),
                  float(np.mean(np.abs(yaw))), per)


def select_model(data: SweepData, obs: fitting.SweepObservations, structure: str | None,
                 twist_mode: str, rigid_end: str | None, val: Validation | None,
                 holdout_k: int, seed: int) -> Selection:
    """Choose structure, twist and rigid end (docs/fitting.md, "Choosing the model")."""
    spacing = data.rig.hsa_spacing_mm
    law = None
    try:
        law = fitting.fit_yaw_law(obs.tau_deg, obs.yaw_deg)
        identifiable, reason = fitting.twist_identifiable(law)
    except FitError as exc:
        identifiable, reason = False, str(exc)
    if twist_mode == "on":
        twist_opts = [True]
        reason = "--twist on" + ("" if identifiable else f" (although {reason})")
    elif twist_mode == "off":
        twist_opts = [False]
        reason = "--twist off"
    else:
        twist_opts = [False, True] if (identifiable and val is not None) else [identifiable]
        reason = ("auto: " + reason + ("" if identifiable else ": twist model off"))
    if rigid_end is None:
        grid, mode = [float(data.rig.rigid_end_mm)], "fixed"
    elif rigid_end == "auto":
        grid, mode = list(fitting.RIGID_END_GRID_MM), "auto"
    else:
        grid, mode = [float(rigid_end)], "fixed"
    structures = [structure] if structure else list(fitting.STRUCTURES)
    if val is not None:
        judged = (f"validation on {len(val.names)} recording(s) ({len(val.theta_deg)} samples): "
                  + ", ".join(Path(n).name for n in val.names))
        ranking: list[Scored] = []
        for s in structures:
            for tw in twist_opts:
                for a in grid:
                    cand = fitting.Candidate(s, tw, a)
                    try:
                        fc = fitting.fit_candidate(obs, cand, spacing)
                    except FitError:
                        continue
                    ranking.append(_score_on_validation(fc, val))
        if not ranking:
            raise FitError("no structure can be fitted to these states (see --structure)")
        ranking.sort(key=lambda r: (r.position_mean_mm, r.n_params))
        best = ranking[0].candidate
        curve = [(r.candidate.rigid_end_mm, r.position_mean_mm) for r in ranking
                 if (r.candidate.structure, r.candidate.twist) == (best.structure, best.twist)]
        curve.sort()
        why = (f"lowest mean position error on the --validate recordings of "
               f"{len(ranking)} candidates" + (f" (structure {structure})" if structure else ""))
        return Selection(twist_mode, best.twist, reason, law, mode, judged, curve, ranking,
                         best, why)
    s = structure or fitting.DEFAULT_STRUCTURE
    tw = twist_opts[0]
    curve = []
    if len(grid) > 1:
        judged = (f"held-out states of the sweep ({holdout_k}-fold, seed {seed}; no --validate "
                  "recordings given)")
        for a in grid:
            err = fitting.holdout_errors(obs, fitting.Candidate(s, tw, a), spacing, holdout_k,
                                         seed)
            curve.append((a, float(err.mean())))
        a_best = min(curve, key=lambda c: c[1])[0]
        why = f"rigid end {a_best:g} mm: lowest held-out position error over 0..30 mm"
    else:
        judged = "not judged (fixed rigid end)"
        a_best = grid[0]
        why = (f"--structure {s}" if structure else "the default structure") + (
            "; rigid end from --rigid-end" if rigid_end is not None else
            "; rigid end from the rig's [geometry] rigid_end_mm")
    return Selection(twist_mode, tw, reason, law, mode, judged, curve, [],
                     fitting.Candidate(s, tw, a_best), why)


def _ranking_table(sel: Selection) -> Table:
    """The best rigid end of every (structure, twist) pair, ranked; paper always shown."""
    best: dict[tuple[str, bool], Scored] = {}
    for r in sel.ranking:
        key = (r.candidate.structure, r.candidate.twist)
        if key not in best:  # the ranking is sorted: the first is that pair's best
            best[key] = r
    # "x paper": against the paper's own model (paper structure, no twist, no rigid ends)
    # when it was a candidate, else the best paper candidate without twist (docs)
    papers = [r for r in sel.ranking if r.candidate.structure == "paper"
              and not r.candidate.twist]
    exact = [r for r in papers if r.candidate.rigid_end_mm == 0.0]
    paper = (exact or papers)[0].position_mean_mm if papers else None
    t = Table(title=f"models ranked by position error ({sel.judged_on})")
    for col in ("rank", "structure", "twist", "rigid end mm", "params", "position mean mm",
                "yaw mean |err| deg", "x paper"):
        t.add_column(col, justify="right")
    for i, (key, r) in enumerate(best.items(), start=1):
        mark = " *" if r.candidate == sel.chosen else ""
        ratio = _fmt(r.position_mean_mm / paper, 3) if paper else "-"
        t.add_row(str(i), key[0] + mark, "on" if key[1] else "off",
                  f"{r.candidate.rigid_end_mm:g}", str(r.n_params), _fmt(r.position_mean_mm),
                  "-" if r.yaw_mean_deg is None else _fmt(r.yaw_mean_deg, 3), ratio)
    return t


def _curve_table(sel: Selection) -> Table:
    t = Table(title=f"rigid end a vs mean position error ({sel.judged_on})")
    t.add_column("a mm", justify="right")
    t.add_column("position mean mm", justify="right")
    for a, e in sel.curve:
        t.add_row(f"{a:g}" + (" *" if a == sel.chosen.rigid_end_mm else ""), _fmt(e))
    return t


def model_text(data: SweepData, chosen: fitting.FittedCandidate,
               fits: dict[str, fitting.FitResult], cv: fitting.CrossValidation | None,
               raw: bool, min_valid: float, selection: Selection) -> str:
    res = chosen.fit
    cand = chosen.candidate
    provenance = {
        "structure": res.structure,
        "twist": cand.twist,
        "rigid_end_mm": cand.rigid_end_mm,
        "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "tool": f"hsa {__version__}",
        "rig": data.rig_origin,
        "from_raw_samples": raw,
        "min_valid_fraction": min_valid,
        "inputs": data.inputs,
        "states": data.counts.as_dict(),
    }
    fit_section: dict[str, Any] = {
        "structure": res.structure,
        "n_states": res.n_states,
        "n_params": res.n_params,
        "r2": res.r2.tolist(),
        "residual_mm": res.residuals.pooled(),
        "residual_per_hsa_mm": res.residuals.per_hsa(),
        "condition_number": res.condition_number,
        "coefficients": {k: list(v) for k, v in res.coefficients.items()},
        "beta0_regression_mm_per_deg": res.beta0_regression.tolist(),
        "beta1_regression_mm": res.beta1_regression.tolist(),
        "structures": {s: {"r2": f.r2.tolist(), "residual_rms_mm": f.residuals.pooled_rms_mm,
                           "condition_number": f.condition_number, "n_params": f.n_params}
                       for s, f in fits.items()},
        **selection.as_dict(),
    }
    if chosen.yaw is not None:
        fit_section["yaw_law"] = chosen.yaw.as_dict()
    if cv is not None:
        fit_section["cv"] = cv.summary()
    model = chosen.model.replace(
        extra={"provenance": _toml_safe(provenance), "fit": _toml_safe(fit_section)})
    text = model.to_toml(header=(
        "hsa model fitted by `hsa fit` (L = beta0 @ theta + beta1, theta deg, L mm, order A-D).\n"
        f"Structure: {res.structure}; twist model {'on' if cand.twist else 'off'}; rigid ends "
        f"{cand.rigid_end_mm:g} mm. [provenance] says from what; [fit] how well."))
    try:  # the file must load back as a model before it replaces anything
        Model.from_dict(tomllib.loads(text), "<fitted model>")
    except (ConfigError, tomllib.TOMLDecodeError) as exc:
        raise FitError(f"the fitted model is not a valid model file ({exc})") from None
    return text


def _matrix_table(title: str, b0: np.ndarray, b1: np.ndarray) -> Table:
    t = Table(title=title)
    t.add_column("HSA")
    for n in HSA_NAMES:
        t.add_column(f"theta_{n}", justify="right")
    t.add_column("beta1 mm", justify="right")
    for i, n in enumerate(HSA_NAMES):
        t.add_row(n, *(_fmt(v, 5) for v in b0[i]), _fmt(b1[i], 3))
    return t


def outcome_line(structure: str, out: Path | None, cv: fitting.CrossValidation | None,
                 recordings: list[str], detail: str = "") -> str:
    """The report's last line: exactly which structure went to --out (or that nothing was
    written), and, when the cross-validation recommends another one, that it was not the
    one written and the command that writes it. ``detail`` (twist, rigid end, why) follows
    the structure in brackets."""
    more = f" ({detail})" if detail else ""
    if out is not None:
        line = f"wrote the {structure} structure to {out}{more}"
    else:
        line = f"nothing written (no --out given; the fit above: {structure}{more})"
    if cv is None:
        return line
    if cv.recommended == structure:
        return line + f"; {structure} is the cross-validation's recommendation"
    if out is not None:
        return (line + f", NOT the cross-validation's recommendation {cv.recommended}: to "
                f"write that one instead, hsa fit {' '.join(recordings)} --structure "
                f"{cv.recommended} --out {out} --force")
    return (line + f"; the {structure} fit above is NOT the cross-validation's recommendation "
            f"{cv.recommended}: to write that one, hsa fit {' '.join(recordings)} --structure "
            f"{cv.recommended} --out MODEL.toml")


def _detail(sel: Selection) -> str:
    c = sel.chosen
    return (f"twist model {'on' if c.twist else 'off'}, rigid end {c.rigid_end_mm:g} mm; "
            f"{sel.why}")


def render_report(data: SweepData, chosen_fc: fitting.FittedCandidate,
                  fits: dict[str, fitting.FitResult], cv: fitting.CrossValidation | None,
                  out: Path | None, recordings: list[str], sel: Selection) -> None:
    chosen = chosen_fc.fit
    c = data.counts
    console.print(f"[bold]hsa fit[/bold]: {len(data.inputs)} file(s), {c.records} state "
                  f"record(s), {c.unique} unique ({c.duplicates_replaced} re-recorded, later "
                  f"file kept); used {c.used}, left out {c.not_settled} not settled and "
                  f"{c.low_tracking} with lost tracking")
    coverage = coverage_line(data, recordings)
    if coverage is not None:
        console.print(escape(coverage), style="yellow" if c.missing else None,
                      soft_wrap=True)
    console.print(f"rig: {escape(data.rig_origin)}")
    for inp in data.inputs:
        if "recovered" in inp:
            console.print(f"[yellow]{inp['path']}: {inp['recovered']}[/yellow]")
    console.print(_matrix_table("beta0,regression (mm/deg) and beta1,regression (full "
                                "least squares)", chosen.beta0_regression,
                                chosen.beta1_regression))
    if chosen.structure != "full":
        console.print(_matrix_table(f"chosen: {chosen.structure}", chosen.beta0_mm_per_deg,
                                    chosen.beta1_mm))
    r = chosen.residuals
    t = Table(title=f"{chosen.structure}: fit per HSA (residual = estimated - observed, mm)")
    for col in ("HSA", "R^2", "mean", "sd", "min", "max", "rms"):
        t.add_column(col, justify="right")
    for i, n in enumerate(HSA_NAMES):
        t.add_row(n, _fmt(chosen.r2[i], 5), _fmt(r.mean_mm[i]), _fmt(r.sd_mm[i]),
                  _fmt(r.min_mm[i]), _fmt(r.max_mm[i]), _fmt(r.rms_mm[i]))
    t.add_row("all", "", _fmt(r.pooled_mean_mm), _fmt(r.pooled_sd_mm), _fmt(r.pooled_min_mm),
              _fmt(r.pooled_max_mm), _fmt(r.pooled_rms_mm))
    console.print(t)
    if chosen.coefficients and len(chosen.coefficients) <= 40:
        t = Table(title=f"{chosen.structure}: coefficients and standard errors (mm, deg)")
        for col in ("coefficient", "value", "standard error"):
            t.add_column(col, justify="right")
        for k, (v, se) in chosen.coefficients.items():
            t.add_row(k, _fmt(v, 6), _fmt(se, 6))
        console.print(t)
    console.print(f"condition number of the {chosen.structure} design: "
                  f"{chosen.condition_number:.4g} (angles in deg and a column of ones)")
    law = sel.yaw_law
    if law is not None:
        console.print(f"observed yaw: psi = {law.yaw_deg_per_deg:.5f} (+- "
                      f"{law.se_yaw_deg_per_deg:.1g}) deg/deg * tau + {law.yaw0_deg:.3f} (+- "
                      f"{law.se_yaw0_deg:.1g}) deg, R^2 {_fmt(law.r2, 4)}, rms "
                      f"{_fmt(law.rms_deg, 3)} deg; tau spans {law.tau_span_deg:.0f} deg")
    console.print(f"twist model: {'on' if sel.twist_on else 'off'} ({escape(sel.twist_reason)})",
                  soft_wrap=True)
    t = Table(title=f"structures on all states (in-sample, rigid end "
                    f"{sel.chosen.rigid_end_mm:g} mm, no twist terms)")
    for col in ("structure", "params", "R^2 A", "R^2 B", "R^2 C", "R^2 D", "rms mm", "cond"):
        t.add_column(col, justify="right")
    for s, f in fits.items():
        t.add_row(s, str(f.n_params), *(_fmt(v, 4) for v in f.r2),
                  _fmt(f.residuals.pooled_rms_mm), f"{f.condition_number:.3g}")
    console.print(t)
    if sel.curve:
        console.print(_curve_table(sel))
    if sel.ranking:
        console.print(_ranking_table(sel))
    if cv is not None:
        t = Table(title=f"{cv.k}-fold cross-validation (seed {cv.seed}): held-out errors "
                        "(in-sweep: a report, not what users can trust)")
        for col in ("structure", "params", "length rms mm", "position mean mm",
                    "position sd mm", "position max mm", "SE mm"):
            t.add_column(col, justify="right")
        for s, res in cv.results.items():
            mark = " *" if s == cv.recommended else ""
            t.add_row(s + mark, str(res.n_params), _fmt(res.length_rmse_mm),
                      _fmt(res.position_mean_mm), _fmt(res.position_sd_mm),
                      _fmt(res.position_max_mm), _fmt(res.position_se_mm))
        console.print(t)
        console.print(f"recommended: [bold]{cv.recommended}[/bold] (lowest held-out position "
                      f"error: {cv.best}; rule: {cv.rule})")
    # Nothing may follow this line: it is what a reader of the last line relies on.
    console.print(escape(outcome_line(chosen.structure, out, cv, recordings, _detail(sel))),
                  soft_wrap=True)


def _rigid_end_option(value: str | None) -> str | None:
    if value is None or value == "auto":
        return value
    try:
        a = float(value)
    except ValueError:
        a = math.nan
    if not (math.isfinite(a) and 0.0 <= a <= 50.0):
        raise InputError(f"--rigid-end {value!r}: expected a length in mm (0..50) or 'auto'")
    return f"{a:g}"


@fit_app.command(DEFAULT_COMMAND)
def fit_recordings(
    recordings: Annotated[list[Path], typer.Argument(
        metavar="REC.mcap...", show_default=False,
        help="Sweep recordings (hsa sweep, or hsa import csv with a state column); several "
        "files of one resumed sweep are merged by state index, the later file winning.")],
    config: ConfigOpt = None,
    structure: Annotated[str | None, typer.Option(
        "--structure", "-s", show_default=False, help="Model structure to write: symmetric "
        "(the default: g_s I + g_a Adj + g_d Diag and a rest length per HSA, least "
        "squares), paper (regression made circulant, beta1 averaged), full (per-HSA "
        "regression), circulant (5 parameters fitted directly), uncoupled (alpha0*I and one "
        "rest length). With --validate and no --structure: the best on validation.")] = None,
    twist: Annotated[str, typer.Option(
        "--twist", help="Twist model (yaw law psi = g tau + psi0 and per-HSA twist terms in "
        "the lengths): auto (on when tau spans a useful range and the observed yaw follows "
        "it; with --validate both are ranked), on, off.")] = "auto",
    rigid_end: Annotated[str | None, typer.Option(
        "--rigid-end", metavar="MM|auto", show_default=False, help="Rigid end a (mm, "
        "0..50) at both ends of every HSA, or 'auto': choose a over 0..30 mm by position "
        "error on the --validate recordings (else on held-out sweep states) and print the "
        "curve. Default: the rig's \\[geometry] rigid_end_mm.")] = None,
    validate: Annotated[list[Path] | None, typer.Option(
        "--validate", metavar="REC.mcap", show_default=False, help="Recordings (hsa play "
        "runs, or folders of them) to judge every candidate on: ranks structures, twist and "
        "rigid-end options by mean position error and writes the best (repeatable).")] = None,
    cv_folds: Annotated[int | None, typer.Option(
        "--cv", metavar="K", show_default=False,
        help="K-fold cross-validation of every structure inside the sweep (held-out length "
        "and position errors) and its recommendation: a report only.")] = None,
    seed: Annotated[int, typer.Option(
        "--seed", help="Seed of the cross-validation (and held-out rigid-end) folds.")] = 0,
    raw: Annotated[bool, typer.Option(
        "--raw", help="Recompute each state from the raw pose samples in its \\[t_settled_s, "
        "t_end_s] window instead of the recorded per-state summary.")] = False,
    min_valid: Annotated[float, typer.Option(
        "--min-valid", metavar="FRACTION",
        help="Leave out states whose base or platform tracking-valid fraction is below "
        "this.")] = 0.9,
    out: Annotated[Path | None, typer.Option(
        "--out", "-o", metavar="MODEL.toml", show_default=False,
        help="Write the fitted model (with \\[twist], \\[range], \\[provenance] and "
        "\\[fit]) here, whole or not at all; an existing file is kept unless --force.")] = None,
    force: ForceOpt = False,
    json_out: JsonOpt = False,
) -> None:
    """Fit L = beta0 theta + beta1 (and the twist model, rigid ends) to the settled states
    of sweep recordings."""
    if structure is not None and structure not in fitting.STRUCTURES:
        raise InputError(f"--structure {structure!r}: expected one of "
                         f"{', '.join(fitting.STRUCTURES)}")
    if twist not in TWIST_MODES:
        raise InputError(f"--twist {twist!r}: expected one of {', '.join(TWIST_MODES)}")
    rigid_end = _rigid_end_option(rigid_end)
    if not 0.0 <= min_valid <= 1.0:
        raise InputError(f"--min-valid {min_valid:g}: expected a fraction between 0 and 1")
    if cv_folds is not None and cv_folds < 2:
        raise InputError(f"--cv {cv_folds}: expected at least 2 folds")
    if out is not None:  # refuse before the work, not after it
        inputs = list(recordings) + list(validate or [])
        if any(out.resolve() == Path(p).resolve() for p in inputs):
            raise InputError(f"--out {out}: is also one of the recordings (expected a new "
                             "model file, not a recording to replace)")
        check_new_output(out, force=force, label=f"--out {out}")
    data = gather_states(list(recordings), config, raw, min_valid)
    names = [str(p) for p in recordings]
    obs = data.observations()
    val = read_validation(list(validate), data.rig) if validate else None
    holdout_k = min(cv_folds or 5, len(data.index))
    sel = select_model(data, obs, structure, twist, rigid_end, val, holdout_k, seed)
    chosen_fc = fitting.fit_candidate(obs, sel.chosen, data.rig.hsa_spacing_mm)
    chosen = chosen_fc.fit
    a = sel.chosen.rigid_end_mm
    lengths = obs.lengths(a)
    fits: dict[str, fitting.FitResult] = {}
    for s in fitting.STRUCTURES:  # the comparison shows what can be fitted here
        try:
            fits[s] = (chosen if s == chosen.structure and chosen.twist is None
                       else fitting.fit_structure(data.theta_deg, lengths, s))
        except FitError:
            continue
    cv = None
    if cv_folds is not None:
        cv = fitting.cross_validate(data.theta_deg, lengths, data.position_mm,
                                    data.rig.hsa_spacing_mm, cv_folds, seed, tuple(fits),
                                    rigid_end_mm=a)
    if np.any(chosen.beta1_mm <= 0):
        raise FitError(f"fitted beta1 {chosen.beta1_mm.tolist()} mm is not positive: expected "
                       "HSA rest lengths (check the mocap offsets and body names)")
    if out is not None:
        write_text(out, model_text(data, chosen_fc, fits, cv, raw, min_valid, sel),
                   force=force, label=f"--out {out}")
    if json_out:
        m = chosen_fc.model
        obj: dict[str, Any] = {
            "structure": chosen.structure,
            "beta0": chosen.beta0_mm_per_deg.tolist(),
            "beta1": chosen.beta1_mm.tolist(),
            "beta0_regression": chosen.beta0_regression.tolist(),
            "beta1_regression": chosen.beta1_regression.tolist(),
            "r2": chosen.r2.tolist(),
            "residual_mm": chosen.residuals.pooled(),
            "residual_per_hsa_mm": chosen.residuals.per_hsa(),
            "condition_number": chosen.condition_number,
            "coefficients": {k: {"value": v, "se": se}
                             for k, (v, se) in chosen.coefficients.items()},
            "n_params": chosen.n_params,
            "n_states": chosen.n_states,
            "rigid_end_mm": a,
            "handedness": list(m.handedness),
            "twist_terms": None if m.twist is None else {
                "yaw_deg_per_deg": m.twist.yaw_deg_per_deg, "yaw0_deg": m.twist.yaw0_deg,
                "tau_scale_deg": m.twist.tau_scale_deg,
                "length_e_mm": list(m.twist.length_e_mm),
                "length_c_mm": list(m.twist.length_c_mm)},
            "range": {"theta_min_deg": m.theta_min_deg.tolist(),
                      "theta_max_deg": m.theta_max_deg.tolist(),
                      "tau_min_deg": m.tau_min_deg, "tau_max_deg": m.tau_max_deg},
            **sel.as_dict(),
            "states": data.counts.as_dict(),
            "structures": {s: _fit_dict(f) for s, f in fits.items()},
            "inputs": data.inputs,
            "rig": data.rig_origin,
            "raw": raw,
            "out": str(out) if out else None,
            "out_structure": chosen.structure if out else None,
            "coverage": coverage_line(data, names),
            "outcome": outcome_line(chosen.structure, out, cv, names, _detail(sel)),
        }
        if cv is not None:
            obj["cv"] = cv.summary()
        print_json(obj)
        if data.counts.missing:
            err_console.print(escape(coverage_line(data, names) or ""), soft_wrap=True)
        return
    render_report(data, chosen_fc, fits, cv, out, names, sel)
