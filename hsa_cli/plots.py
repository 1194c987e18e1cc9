"""PNG figures like the paper's for ``hsa evaluate --plot DIR`` (matplotlib, Agg backend).

matplotlib is an optional extra (``pip install 'hsa[plot]'``); it is imported only here and
only when figures are asked for, so the rest of the tool works without it.

Figures written:

* ``length_error.png`` — histograms of the per-HSA length error (estimated - observed) of
  the baseline (uncoupled), the model (coupled) and every ``--compare`` model, the paper's
  Fig. "coupled_errorl";
* ``comparison_<recording>.png`` — per recording, over time: (a) servo angles, (b) observed
  vs estimated platform position, (c) observed vs estimated HSA lengths, (d) observed vs
  estimated alpha and phi, (e) observed vs estimated yaw; the paper's Fig. "comparison";
* ``position_error_by_speed.png`` — distribution of the position error per servo speed
  (box plot), the paper's Fig. "position_error".

Every figure names the model file(s) it shows (``Evaluation.name_of``).

Two recordings with one file name (``a/run.mcap``, ``b/run.mcap``) get
``comparison_run.png`` and ``comparison_run_2.png``. The files follow the output policy of
:mod:`hsa_cli.files`: the folder is created (its parent must exist), every existing figure is
refused without ``--force`` before the first one is written, and each PNG is written whole
or not at all with the umask's permissions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import evaluation as ev
from hsa_cli.errors import InputError
from hsa_cli.files import atomic_write, check_new_output, check_output_folder, ensure_output_dir
from hsa_cli.model import HSA_NAMES

MAX_POINTS = 20_000  # per line: enough for a readable figure, fast for hour-long runs
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def require_matplotlib() -> Any:
    """The pyplot module on the Agg backend, or a one-line InputError saying how to get it."""
    try:
        import matplotlib
    except ImportError:
        raise InputError(
            "--plot needs matplotlib, which is not installed (install the "
            "optional extra: pip install 'hsa[plot]')"
        ) from None
    matplotlib.use("Agg", force=True)  # files only: never needs a display
    import matplotlib.pyplot as plt

    return plt


LENGTH_ERROR = "length_error.png"
BY_SPEED = "position_error_by_speed.png"


def comparison_names(sources: list[str]) -> list[str]:
    """The comparison figure's file name per recording, unique within one run."""
    names: list[str] = []
    seen: dict[str, int] = {}
    for src in sources:
        stem = Path(src).stem
        seen[stem] = seen.get(stem, 0) + 1
        names.append(
            f"comparison_{stem}.png" if seen[stem] == 1 else f"comparison_{stem}_{seen[stem]}.png"
        )
    return names


def figure_names(sources: list[str]) -> list[str]:
    """Every file :func:`write_figures` may write for these recordings."""
    return [LENGTH_ERROR, *comparison_names(sources), BY_SPEED]


def check_figure_folder(folder: Path) -> None:
    """--plot DIR before the work: a folder, or a new one whose parent exists."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(
            f"--plot {folder}: exists and is not a folder (expected a folder for the figures)"
        )
    if not folder.exists():
        check_output_folder(folder, f"--plot {folder}")


def check_figures(folder: Path, sources: list[str], force: bool) -> None:
    """Refuse (without ``force``) before anything is written if any figure exists."""
    check_figure_folder(folder)
    if Path(folder).is_dir():
        for name in figure_names(sources):
            check_new_output(Path(folder) / name, force=force, label=f"--plot {folder}")


def _save(fig: Any, path: Path, force: bool = True) -> None:
    """Write the PNG whole or not at all (hsa_cli.files.atomic_write)."""
    with atomic_write(path, force=force, label=f"--plot {path}", binary=True, fsync=False) as fh:
        fig.savefig(fh, dpi=120, format="png")


def _every(n: int) -> slice:
    return slice(None, None, max(1, -(-n // MAX_POINTS)))


def length_error_figure(plt: Any, result: ev.Evaluation) -> Any:
    names = list(result.errors)
    fig, axes = plt.subplots(
        1, len(names), figsize=(5 * len(names), 3.8), sharey=True, squeeze=False
    )
    all_err = np.concatenate([result.errors[n].length_mm.ravel() for n in names])
    lo, hi = np.percentile(all_err, [0.5, 99.5]) if all_err.size else (-1.0, 1.0)
    bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 41)
    for ax, name in zip(axes[0], reversed(names), strict=True):  # baseline first, as the paper
        e = result.errors[name].length_mm
        for j, h in enumerate(HSA_NAMES):
            ax.hist(e[:, j], bins=bins, histtype="step", color=COLOURS[j], label=f"L{h}")
        s = ev.stats_of(e)
        ax.set_title(
            f"{name} ({result.name_of(name)}): mean {s.mean:.2f} mm, sd {s.sd:.2f} mm", fontsize=9
        )
        ax.set_xlabel("length error, estimated - observed (mm)")
        ax.axvline(0.0, color="k", lw=0.8)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("samples")
    fig.tight_layout()
    return fig


def comparison_figure(
    plt: Any, result: ev.Evaluation, index: np.ndarray, title: str, model: str = "model"
) -> Any:
    s = result.samples
    sl = _every(index.size)
    idx = index[sl]
    t = s.time_s[idx] - s.time_s[index[0]]
    obs, pred = result.observed_for(model), result.predicted[model]
    fig, ax = plt.subplots(5, 1, figsize=(10, 13), sharex=True)
    fig.suptitle(f"{model}: {result.name_of(model)}", fontsize=10)
    for j, h in enumerate(HSA_NAMES):
        ax[0].plot(t, s.theta_deg[idx, j], color=COLOURS[j], label=f"theta {h}")
    ax[0].set_ylabel("servo angle (deg)")
    ax[0].set_title(f"(a) inputs — {title}")
    for j, axis in enumerate("xyz"):
        ax[1].plot(t, obs.position_mm[idx, j], color=COLOURS[j], label=f"{axis} observed")
        ax[1].plot(
            t, pred.position_mm[idx, j], color=COLOURS[j], ls="--", label=f"{axis} estimated"
        )
    ax[1].set_ylabel("position (mm)")
    ax[1].set_title("(b) platform centre in frame B")
    for j, h in enumerate(HSA_NAMES):
        ax[2].plot(t, obs.lengths_mm[idx, j], color=COLOURS[j], label=f"L{h} observed")
        ax[2].plot(t, pred.lengths_mm[idx, j], color=COLOURS[j], ls="--", label=f"L{h} estimated")
    ax[2].set_ylabel("length (mm)")
    ax[2].set_title("(c) HSA lengths")
    ax[3].plot(t, obs.alpha_deg[idx], color=COLOURS[0], label="alpha observed")
    ax[3].plot(t, pred.alpha_deg[idx], color=COLOURS[0], ls="--", label="alpha estimated")
    valid = result.errors[model].phi_valid[idx]
    ax[3].plot(t[valid], obs.phi_deg[idx][valid], ".", ms=2, color=COLOURS[1], label="phi observed")
    ax[3].plot(
        t[valid], pred.phi_deg[idx][valid], ".", ms=2, color=COLOURS[3], label="phi estimated"
    )
    ax[3].set_ylabel("angle (deg)")
    ax[3].set_title(
        f"(d) orientation (phi where observed alpha > {result.phi_min_alpha_deg:g} deg)"
    )
    ax[4].plot(t, obs.yaw_deg[idx], color=COLOURS[2], label="yaw observed")
    ax[4].plot(t, pred.yaw_deg[idx], color=COLOURS[2], ls="--", label="yaw estimated")
    ax[4].set_ylabel("yaw (deg)")
    ax[4].set_title("(e) twist about the platform normal (swing-twist yaw)")
    ax[4].set_xlabel("time (s)")
    for a in ax:
        a.legend(fontsize=7, ncol=4, loc="upper right")
    fig.tight_layout()
    return fig


def position_by_speed_figure(plt: Any, result: ev.Evaluation, model: str = "model") -> Any:
    groups = ev.speed_groups(result.samples.speed_rpm)
    err = result.errors[model].position_mm
    fig, ax = plt.subplots(figsize=(max(5, 1.3 * len(groups) + 2), 4))
    data = [err[idx] for idx in groups.values()]
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(groups) + 1), list(groups))
    ax.plot(range(1, len(groups) + 1), [d.mean() for d in data], "o", color="tab:red", label="mean")
    ax.set_xlabel("servo speed (rpm)")
    ax.set_ylabel("position error (mm)")
    ax.set_title(f"Position error by speed ({model}: {result.name_of(model)})")
    ax.legend()
    fig.tight_layout()
    return fig


def write_figures(
    folder: Path,
    result: ev.Evaluation,
    sources: list[str],
    *,
    force: bool = True,
    incomplete: dict[int, str] | None = None,
) -> list[Path]:
    """Write every figure into ``folder`` (created; its parent must exist); returns the
    paths written. Without ``force`` an existing figure is refused before any is written.
    ``incomplete``: source index -> why that run is incomplete (said in its figure)."""
    plt = require_matplotlib()
    folder = Path(folder)
    check_figures(folder, sources, force)
    ensure_output_dir(folder, f"--plot {folder}")
    incomplete = incomplete or {}
    written: list[Path] = []

    def emit(fig: Any, name: str) -> None:
        path = folder / name
        try:
            _save(fig, path, force)
        finally:
            plt.close(fig)
        written.append(path)

    emit(length_error_figure(plt, result), LENGTH_ERROR)
    for i, (name, file_name) in enumerate(zip(sources, comparison_names(sources), strict=True)):
        index = np.flatnonzero(result.samples.source == i)
        if index.size:
            title = name if i not in incomplete else f"{name} — INCOMPLETE: {incomplete[i]}"
            emit(comparison_figure(plt, result, index, title), file_name)
    emit(position_by_speed_figure(plt, result), BY_SPEED)
    return written
