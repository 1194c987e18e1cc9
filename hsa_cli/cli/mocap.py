"""``hsa mocap bodies --mocap URL``: the streamed rigid bodies, like Motive's asset list.

Connects (NatNet: CONNECT, SERVERINFO, REQUEST_MODELDEF -> MODELDEF), watches the frames for
``--seconds`` and lists every rigid body: name, Motive id, tracking state and the fraction of
frames it was tracked in, mean marker error, last tracked position; then says which of the
rig's bodies (rig.toml [mocap] base_body / platform_body) are missing or not tracked. The
tally is ``hsa_cli.mocap.BodySurvey``; see docs/natnet.md ("Listing the bodies").
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import typer

from hsa_cli.cli.common import (
    ConfigOpt,
    JsonOpt,
    SimConfigOpt,
    SimSeedOpt,
    console,
    print_json,
)
from hsa_cli.errors import InputError

mocap_app = typer.Typer(
    help="The motion-capture stream: hsa mocap bodies lists its rigid bodies and tracking.",
    no_args_is_help=True,
    add_completion=False,
)

MAX_SECONDS = 3600.0


def watch(source: Any, clock: Any, seconds: float, survey: Any) -> None:
    """Poll ``source`` for ``seconds`` on ``clock`` (the wall clock for hardware; the
    simulated rig's fast clock moves as it is polled), every frame into ``survey``."""
    deadline = clock.now() + seconds
    while True:
        remaining = deadline - clock.now()
        if remaining <= 0:
            break
        survey.extend(source.poll(min(remaining, 0.1)))


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, spec)


@mocap_app.command("bodies")
def bodies(
    mocap: Annotated[
        str,
        typer.Option(
            "--mocap",
            help="Motion capture: natnet://SERVER?local=IP&mode=unicast|multicast&... or 'sim'.",
            show_default=False,
        ),
    ],
    seconds: Annotated[
        float,
        typer.Option(
            "--seconds",
            help="How long to watch the frames for the tracking state (s, > 0).",
        ),
    ] = 1.0,
    config: ConfigOpt = None,
    seed: SimSeedOpt = None,
    sim_config: SimConfigOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """The streamed rigid bodies: name, Motive id, tracking and error, position.

    Bodies come from NatNet's model definitions (MODELDEF; the simulated rig's own two
    with --mocap sim) and from the frames seen in --seconds. State: tracked (in the latest
    frame), lost (tracked earlier, not now), untracked (streamed, never tracked), not
    streamed (described, in no frame). The rig's bodies (base_body and platform_body in
    the mocap table of --config) that are missing are named at the end.
    """
    from hsa_cli.backends import open_rig
    from hsa_cli.mocap import BodySurvey
    from hsa_cli.model import load_rig
    from hsa_cli.protocols import DescribedMocapSource

    if not (math.isfinite(seconds) and 0 < seconds <= MAX_SECONDS):
        raise InputError(f"--seconds {seconds:g}: expected a duration > 0 and <= {MAX_SECONDS:g} s")
    rig = load_rig(config)
    with open_rig(
        mocap=mocap,
        rig=rig,
        seed=seed,
        sim_config=sim_config,
        need_servos=False,
        need_mocap=True,
    ) as h:
        source = h.mocap
        assert source is not None  # need_mocap=True: open_rig opens one or raises
        described = source.body_descriptions() if isinstance(source, DescribedMocapSource) else []
        survey = BodySurvey(described)
        watch(source, h.clock, seconds, survey)
        if isinstance(source, DescribedMocapSource):  # MODELDEF may have changed meanwhile
            for d in source.body_descriptions():
                survey.describe(d)
        stats = source.stats
        server = getattr(source, "server_info", None)
        version = getattr(source, "natnet_version", None)
    roles = {rig.base_body: "base", rig.platform_body: "platform"}
    listing = survey.statuses(roles)
    missing = survey.missing([rig.base_body, rig.platform_body])
    not_tracked = [
        b.name for b in listing if b.role is not None and b.state in ("untracked", "not streamed")
    ]
    result = {
        "mocap": mocap,
        "seconds": seconds,
        "frames": survey.frames,
        "rate_hz": survey.rate_hz,
        "server": None
        if server is None
        else {
            "application": server.app_name,
            "version": ".".join(map(str, server.app_version)),
            "natnet": None if version is None else f"{version[0]}.{version[1]}",
        },
        "bodies": [b.as_dict() for b in listing],
        "rig_bodies": {"base": rig.base_body, "platform": rig.platform_body},
        "missing": missing,
        "not_tracked": not_tracked,
        "stats": {
            "dropped_frames": stats.dropped_frames,
            "malformed_packets": stats.malformed_packets,
            "foreign_packets": stats.foreign_packets,
        },
    }
    if json_out:
        print_json(result)
        return
    _print(result, listing, missing, not_tracked, rig)


def _print(
    result: dict[str, Any], listing: list[Any], missing: list[str], nt: list[str], rig: Any
) -> None:
    from rich.table import Table

    srv = result["server"]
    head = f"{result['mocap']}: {result['frames']} frames in {result['seconds']:g} s"
    dropped = result["stats"]["dropped_frames"]
    notes = [] if result["rate_hz"] is None else [f"{result['rate_hz']:.1f} Hz"]
    if dropped:  # the rate is the stream's (server clock): say what did not arrive
        notes.append(f"{dropped} dropped")
    if notes:
        head += f" ({'; '.join(notes)})"
    if srv is not None:
        head += f"; {srv['application']} {srv['version']}, NatNet {srv['natnet']}"
    console.print(head, highlight=False, markup=False)
    # numbers never fold (a folded "850." over "1" reads as another number); the role
    # column only when a role is not the body's own name, so 80 columns hold the table
    t = Table(title="rigid bodies")
    markers = any(b.markers is not None for b in listing)
    roles = any(b.role is not None and b.role != b.name for b in listing)
    cols = [
        ("name", "left"),
        ("id", "right"),
        *([("role", "left")] if roles else []),
        ("state", "left"),
        ("tracked\n%", "right"),
        ("err\nmm", "right"),
        ("x mm", "right"),
        ("y mm", "right"),
        ("z mm", "right"),
    ]
    if markers:
        cols.append(("markers", "right"))
    for col, justify in cols:
        # narrow terminals: names fold, states and numbers stay whole; never an ellipsis
        whole = col not in ("name", "role")  # headers may still wrap
        t.add_column(
            col,
            justify=justify,  # type: ignore[arg-type]
            overflow="fold",
            no_wrap=whole,
            min_width=8 if col == "name" else None,
        )
    for b in listing:
        p = b.position_mm or (None, None, None)
        row = [
            b.name,
            "-" if b.body_id is None else str(b.body_id),
            *([b.role or ""] if roles else []),
            b.state,
            f"{100.0 * b.fraction_tracked:.1f}",
            _fmt(b.mean_error_mm, ".3f"),
            _fmt(p[0], ".1f"),
            _fmt(p[1], ".1f"),
            _fmt(p[2], ".1f"),
        ]
        if markers:
            row.append("-" if b.markers is None else str(b.markers))
        t.add_row(*row)
    if listing:
        console.print(t)
    else:
        console.print("no rigid bodies (none described, none in the frames)")
    for name, key in ((rig.base_body, "base_body"), (rig.platform_body, "platform_body")):
        if name in missing:
            console.print(
                f"missing: '{name}' ([mocap] {key} of {rig.source}) is not streamed: create "
                "the rigid body in Motive (or fix the name in the rig config)",
                highlight=False,
                markup=False,
            )
        elif name in nt:
            console.print(
                f"not tracked: '{name}' ([mocap] {key}) is streamed but was never tracked "
                f"in {result['seconds']:g} s (markers visible to the cameras?)",
                highlight=False,
                markup=False,
            )
    if not missing and not nt:
        console.print(
            f"the rig's bodies '{rig.base_body}' and '{rig.platform_body}' are both streamed",
            highlight=False,
            markup=False,
        )


def register(app: typer.Typer) -> None:
    app.add_typer(
        mocap_app,
        name="mocap",
        help="The motion-capture stream: hsa mocap bodies lists its rigid bodies and tracking.",
    )
