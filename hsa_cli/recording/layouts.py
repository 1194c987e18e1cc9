"""The one table of message layouts: what each topic's JSON message looks like, byte for byte.

Every message hsa writes is compact JSON with a fixed key order. ``LAYOUTS`` says, per
schema, the topic, the message template and its fields (kind, unit, whether it may be
``null``). The writer builds its %-templates from it (``percent_template``) and the reader
builds its regexes (``regex``) and the keys its fixed-point bulk path checks (``keys``)
from the same entries, so encoding and decoding cannot disagree: change a key here and
both follow. docs/recording-format.md prints the table.

A template is the message text with ``$name`` where field ``name``'s value goes. Field
kinds: ``stamp`` ({sec, nsec}), ``str`` (a JSON string), ``fixed`` (a measured number,
``%.9f`` fixed point), ``num`` (Python's shortest round-trip form), ``int``, ``bool``,
compound ``xyz`` / ``xyzw`` (an object of fixed numbers) and ``vec4`` (an array of four,
its element kind given by ``item``), ``list`` (items of another layout) and ``json`` (any
JSON: a message checked against its schema instead, hsa.SweepState).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from typing import Any

from hsa_cli.recording.jsoncheck import compile_schema

RECORDING_FORMAT = "2"  # 2: /tf is one foxglove.FrameTransforms per frame
WORLD_FRAME = "world"  # frame_id of every pose: Motive's world frame
TF_TOPIC = "/tf"
# The viewers' Z-up frame (issue 17): one foxglove.FrameTransforms on TF_STATIC_TOPIC at the
# start of every recording, parent ZUP_FRAME, child WORLD_FRAME (see zup_rotation_xyzw)
TF_STATIC_TOPIC = "/tf_static"
ZUP_FRAME = "world_zup"
UP_AXES = ("y", "z")  # the motion capture's up axis (rig.toml [mocap] up_axis)
SERVO_STATE_TOPIC = "/servo/state"
SERVO_TARGETS_TOPIC = "/servo/targets"
SWEEP_STATE_TOPIC = "/sweep/state"
META_NAME = "hsa"  # the metadata record that says what made the file
JSON_ENCODING = "json"  # the only message encoding hsa decodes
FIXED = "%.9f"  # measured numbers: 1 nm, 1e-9 of a unit quaternion, 1 ns


def zup_rotation_xyzw(up_axis: str) -> tuple[float, float, float, float]:
    """Rotation (x, y, z, w) of the ``world`` frame in ``world_zup``: +90 deg about x for a
    Y-up world (the world's +y, Motive's default up, becomes ``world_zup``'s +z; its +z
    becomes -y), identity for a Z-up one. ``up_axis``: "y" or "z"."""
    if up_axis == "y":
        h = math.sqrt(0.5)
        return (h, 0.0, 0.0, h)
    if up_axis == "z":
        return (0.0, 0.0, 0.0, 1.0)
    raise ValueError(f"up_axis {up_axis!r}: expected one of {', '.join(UP_AXES)}")


def pose_topic(body: str) -> str:
    return f"/mocap/{body}/pose"


def tracking_topic(body: str) -> str:
    return f"/mocap/{body}/tracking"


@dataclass(frozen=True)
class Field:
    """One field of a message: ``kind`` (see the module doc), ``unit`` ('' = none),
    ``nullable`` (the schema allows null; the reader maps it to NaN), ``item`` (element
    kind of a vec4)."""

    name: str
    kind: str
    unit: str = ""
    nullable: bool = False
    item: str = ""
    about: str = ""


@dataclass(frozen=True)
class Layout:
    """A message layout: schema name, topic (``<body>`` = the rigid body's name), template."""

    schema: str
    topic: str
    template: str
    fields: tuple[Field, ...] = field(default_factory=tuple)
    per: str = ""

    def field(self, name: str) -> Field:
        return next(f for f in self.fields if f.name == name)


_STAMP = Field("timestamp", "stamp", "s", about="host receive time = log_time")

POSE = Layout(
    "foxglove.PoseInFrame",
    "/mocap/<body>/pose",
    '{"timestamp":$timestamp,"frame_id":$frame_id,'
    '"pose":{"position":$position,"orientation":$orientation}}',
    (
        _STAMP,
        Field("frame_id", "str", about="world"),
        Field("position", "xyz", "m"),
        Field("orientation", "xyzw", "quaternion"),
    ),
    per="body per mocap frame",
)
FRAME_TRANSFORM = Layout(
    "foxglove.FrameTransform",
    "/tf (format 1; items of FrameTransforms)",
    '{"timestamp":$timestamp,"parent_frame_id":$parent_frame_id,'
    '"child_frame_id":$child_frame_id,"translation":$translation,"rotation":$rotation}',
    (
        _STAMP,
        Field("parent_frame_id", "str", about="world"),
        Field("child_frame_id", "str", about="the body's name"),
        Field("translation", "xyz", "m"),
        Field("rotation", "xyzw", "quaternion"),
    ),
    per="body per mocap frame",
)
FRAME_TRANSFORMS = Layout(
    "foxglove.FrameTransforms",
    f"{TF_TOPIC}; {TF_STATIC_TOPIC}",
    '{"transforms":[$transforms]}',
    (Field("transforms", "list", item="foxglove.FrameTransform", about="one per body"),),
    per=f"mocap frame; once ({ZUP_FRAME} -> {WORLD_FRAME})",
)
TRACKING = Layout(
    "hsa.Tracking",
    "/mocap/<body>/tracking",
    '{"timestamp":$timestamp,"body":$body,"body_id":$body_id,"valid":$valid,'
    '"mean_error_m":$mean_error_m,"frame_number":$frame_number,'
    '"motive_time_s":$motive_time_s}',
    (
        _STAMP,
        Field("body", "str"),
        Field("body_id", "int", about="Motive's id"),
        Field("valid", "bool", about="Motive's tracking-valid flag"),
        Field("mean_error_m", "fixed", "m"),
        Field("frame_number", "int"),
        Field("motive_time_s", "fixed", "s", nullable=True, about="Motive's clock"),
    ),
    per="body per mocap frame",
)
SERVO_STATE = Layout(
    "hsa.ServoState",
    SERVO_STATE_TOPIC,
    '{"timestamp":$timestamp,"theta_deg":$theta_deg,"pulse_us":$pulse_us,"moving":$moving}',
    (
        _STAMP,
        Field(
            "theta_deg",
            "vec4",
            "deg",
            nullable=True,
            item="fixed",
            about="null: servo off or not finite",
        ),
        Field("pulse_us", "vec4", "us", nullable=True, item="fixed"),
        Field("moving", "bool"),
    ),
    per="servo poll",
)
SERVO_TARGETS = Layout(
    "hsa.ServoTargets",
    SERVO_TARGETS_TOPIC,
    '{"timestamp":$timestamp,"theta_deg":$theta_deg,"pulse_us":$pulse_us,"speed_rpm":$speed_rpm}',
    (
        _STAMP,
        Field("theta_deg", "vec4", "deg", nullable=True, item="num"),
        Field("pulse_us", "vec4", "us", nullable=True, item="num"),
        Field("speed_rpm", "num", "rpm", nullable=True, about="null = unlimited"),
    ),
    per="command sent",
)
SWEEP_STATE = Layout(
    "hsa.SweepState",
    SWEEP_STATE_TOPIC,
    "$state",
    (Field("state", "json", nullable=True, about="see sweep_state_summary"),),
    per="finished sweep state",
)

LAYOUTS: dict[str, Layout] = {
    lay.schema: lay
    for lay in (
        POSE,
        FRAME_TRANSFORMS,
        TRACKING,
        SERVO_STATE,
        SERVO_TARGETS,
        SWEEP_STATE,
        FRAME_TRANSFORM,
    )
}
SCHEMA_NAMES = tuple(LAYOUTS)  # the last: /tf of format-1 files

# -- the schema texts shipped beside this module -----------------------------------------


@cache
def schema_text(name: str) -> str:
    """The JSON schema text shipped for ``name`` (e.g. ``"hsa.SweepState"``)."""
    return (
        resources.files("hsa_cli.recording")
        .joinpath("schemas", f"{name}.json")
        .read_text(encoding="utf-8")
    )


@cache
def schema(name: str) -> dict[str, Any]:
    return json.loads(schema_text(name))


@cache
def schema_check(name: str) -> Any:
    """The checker of ``name``'s schema, compiled once (see jsoncheck: no jsonschema
    dependency at run time)."""
    return compile_schema(schema(name))


# -- templates expanded to scalar slots --------------------------------------------------

_COMPOUND = {
    "xyz": '{"x":$.x,"y":$.y,"z":$.z}',
    "xyzw": '{"x":$.x,"y":$.y,"z":$.z,"w":$.w}',
    "vec4": "[$.0,$.1,$.2,$.3]",
    "stamp": '{"sec":$.sec,"nsec":$.nsec}',
}
_SLOT = re.compile(r"\$([A-Za-z_][A-Za-z_0-9]*)")


def _pieces(template: str) -> list[str]:
    """``template`` split into literal, name, literal, name, ..., literal."""
    return _SLOT.split(template)


@cache
def flat(schema_name: str) -> tuple[tuple[str, ...], tuple[tuple[str, str, bool], ...]]:
    """The layout as scalar slots: (literals (n+1,), slots (n,) of (name, kind, nullable))
    with compound fields expanded (``position.x``, ``theta_deg.0``, ``timestamp.sec``)."""
    lay = LAYOUTS[schema_name]
    lits: list[str] = [""]
    slots: list[tuple[str, str, bool]] = []
    parts = _pieces(lay.template)
    for i, part in enumerate(parts):
        if i % 2 == 0:
            lits[-1] += part
            continue
        f = lay.field(part)
        if f.kind in _COMPOUND:
            sub = _pieces(_COMPOUND[f.kind].replace("$.", "$" + f.name + "__"))
            kind = "int" if f.kind == "stamp" else (f.item or "fixed")
            for j, sp in enumerate(sub):
                if j % 2 == 0:
                    lits[-1] += sp
                else:
                    slots.append((sp.replace("__", "."), kind, f.nullable))
                    lits.append("")
        else:
            slots.append((f.name, f.kind, f.nullable))
            lits.append("")
    return tuple(lits), tuple(slots)


def _from_key(lit: str, name: str) -> str:
    """``lit`` cut to start at the key of field ``name`` (``"position":{"x":`` of
    ``,"pose":{"position":{"x":``): what other writers with other keys before agree on."""
    at = lit.rfind('"' + name.split(".")[0] + '"')
    return lit[at:] if at >= 0 else lit


def keys(schema_name: str, names: tuple[str, ...]) -> tuple[bytes, ...]:
    """The literal bytes right before each of the scalar slots ``names`` (the first from
    its own key on): what the reader's fixed-point path checks in front of each number."""
    lits, slots = flat(schema_name)
    index = {s[0]: i for i, s in enumerate(slots)}
    out = [lits[index[n]] for n in names]
    out[0] = _from_key(out[0], names[0])
    return tuple(o.encode() for o in out)


def after(schema_name: str, name: str) -> bytes:
    """The literal bytes right after scalar slot ``name``."""
    lits, slots = flat(schema_name)
    i = next(i for i, s in enumerate(slots) if s[0] == name)
    return lits[i + 1].encode()


_V = rb"([^,}\]]*)"  # one value; float() of the captures decides whether they were numbers


@cache
def regex(schema_name: str, first: str) -> tuple[re.Pattern[bytes], tuple[str, ...]]:
    """A regex over the message text from the literal before scalar slot ``first`` to the
    end, one capture per slot (numbers and ints as text, bools as true/false), and the
    captured slots' names."""
    lits, slots = flat(schema_name)
    i0 = next(i for i, s in enumerate(slots) if s[0] == first)
    pat = re.escape(_from_key(lits[i0], first).encode())
    names = []
    for i in range(i0, len(slots)):
        name, kind, _null = slots[i]
        if kind in ("str", "json", "list"):
            raise ValueError(f"{schema_name}: no regex past string slot {name}")
        pat += rb"(true|false)" if kind == "bool" else _V
        lit = lits[i + 1] if i + 1 < len(slots) else lits[i + 1][:1]  # the end: one byte
        pat += re.escape(lit.encode())
        names.append(name)
    return re.compile(pat), tuple(names)


def percent_template(
    schema_name: str, consts: dict[str, str] | None = None, whole: tuple[str, ...] = ()
) -> str:
    """A %-format template of the message: constant fields (``consts``, JSON-encoded here)
    filled in, fields named in ``whole`` (compound or nullable) taken as one ``%s`` the
    caller formats (``compound_template``), a timestamp as ``%s``, fixed numbers ``%.9f``,
    ints ``%d``, everything else ``%s``."""
    lay = LAYOUTS[schema_name]
    consts = consts or {}
    out = []
    for i, part in enumerate(_pieces(lay.template)):
        if i % 2 == 0:
            out.append(part.replace("%", "%%"))
            continue
        f = lay.field(part)
        if part in consts:
            out.append(json.dumps(consts[part]).replace("%", "%%"))
        elif (
            part in whole
            or f.kind in ("stamp", "str", "bool", "json", "list", "num")
            or (f.kind in _COMPOUND)
            or f.nullable
        ):
            out.append("%s")
        elif f.kind == "fixed":
            out.append(FIXED)
        elif f.kind == "int":
            out.append("%d")
        else:
            raise ValueError(f"{schema_name}.{part}: kind {f.kind}")
    return "".join(out)


def compound_template(kind: str) -> str:
    """The %-template of a compound field of fixed numbers (``xyz``, ``xyzw``, ``vec4``)."""
    return "".join(
        p if i % 2 == 0 else FIXED
        for i, p in enumerate(_pieces(_COMPOUND[kind].replace("$.", "$v")))
    )


def stamp(t_ns: int) -> str:
    """A timestamp field's text."""
    return f'{{"sec":{t_ns // 1_000_000_000},"nsec":{t_ns % 1_000_000_000}}}'


def table_markdown() -> str:
    """The layout table as Markdown (docs/recording-format.md prints it)."""
    rows = [
        "| schema | topic | one message per | field | kind | unit | nullable |",
        "|---|---|---|---|---|---|---|",
    ]
    for lay in LAYOUTS.values():
        for j, f in enumerate(lay.fields):
            kind = f.kind + (f" of {f.item}" if f.item else "")
            rows.append(
                f"| {lay.schema if j == 0 else ''} | {lay.topic if j == 0 else ''} "
                f"| {lay.per if j == 0 else ''} | `{f.name}` | {kind} | "
                f"{f.unit} | {'yes' if f.nullable else ''} |"
            )
    return "\n".join(rows)


__all__ = [
    "FIXED",
    "JSON_ENCODING",
    "LAYOUTS",
    "META_NAME",
    "RECORDING_FORMAT",
    "SCHEMA_NAMES",
    "SERVO_STATE_TOPIC",
    "SERVO_TARGETS_TOPIC",
    "SWEEP_STATE_TOPIC",
    "TF_STATIC_TOPIC",
    "TF_TOPIC",
    "UP_AXES",
    "WORLD_FRAME",
    "ZUP_FRAME",
    "Field",
    "Layout",
    "after",
    "compound_template",
    "flat",
    "keys",
    "percent_template",
    "pose_topic",
    "regex",
    "schema",
    "schema_check",
    "schema_text",
    "stamp",
    "table_markdown",
    "tracking_topic",
    "zup_rotation_xyzw",
]
