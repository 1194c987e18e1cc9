"""The dependency-free schema checker agrees with jsonschema on every shipped schema: on
real messages (all valid) and on messages with one leaf replaced by arbitrary JSON."""

from __future__ import annotations

import copy
import json

import jsonschema
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hsa_cli.errors import RecordingError
from hsa_cli.recording import RecordingWriter, read_recording
from hsa_cli.recording.jsoncheck import compile_schema
from hsa_cli.recording.layouts import SCHEMA_NAMES, schema

from ..conftest import REPO

SAMPLES = REPO / "recordings"


@pytest.fixture(scope="module")
def examples():
    """Up to 20 real messages of each schema, from the sample recordings."""
    out: dict[str, list] = {}
    for path in (SAMPLES / "sweep_sim.mcap", SAMPLES / "plays" / "composite_15rpm.mcap"):
        rec = read_recording(path)
        for ti in rec.topics():
            out.setdefault(ti.schema_name, []).extend(rec.messages(ti.topic)[:20])
    return out


def _agree(name: str, msg) -> bool:
    ours = compile_schema(schema(name))(msg, "m") is None
    theirs = jsonschema.Draft7Validator(schema(name)).is_valid(msg)
    return ours == theirs


def test_real_messages_are_valid(examples):
    assert set(examples) >= set(SCHEMA_NAMES) - {"foxglove.FrameTransform"}
    for name, msgs in examples.items():
        check = compile_schema(schema(name))
        for m in msgs:
            assert check(m, "m") is None, (name, m)


def _leaves(value, path=()):
    yield path
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _leaves(v, (*path, i))


JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-3, 3)
    | st.floats(-2, 2)
    | st.text(max_size=3)
    | st.sampled_from(["settled", "bad", "timeout", 1.0, 0.5, -1, 1e9]),
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(st.sampled_from(["x", "index", "position_m", "w"]), inner, max_size=3)
    ),
    max_leaves=6,
)


def _mutated(original, path, action, value=None):
    """A copy of ``original`` with the node at ``path`` deleted ("delete"), grown by one
    entry ("grow": ``value`` appended to a list, or under a new key of an object), or
    replaced by ``value`` ("replace"); None when a scalar cannot grow."""
    msg = copy.deepcopy(original)
    if not path:
        return copy.deepcopy(value) if action == "replace" else None
    parent = msg
    for key in path[:-1]:
        parent = parent[key]
    target = parent[path[-1]]
    if action == "delete":
        del parent[path[-1]]
    elif action == "grow":
        if isinstance(target, list):
            target.append(copy.deepcopy(value))
        elif isinstance(target, dict):
            target["extra_key"] = copy.deepcopy(value)
        else:
            return None
    else:
        parent[path[-1]] = copy.deepcopy(value)
    return msg


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_one_leaf_changed_agrees_with_jsonschema(examples, data):
    name = data.draw(st.sampled_from(sorted(examples)))
    original = data.draw(st.sampled_from(examples[name]))
    path = data.draw(st.sampled_from(list(_leaves(original))))
    action = data.draw(st.sampled_from(["replace", "delete", "grow"]))
    msg = _mutated(original, path, action, data.draw(JSON))
    if msg is not None:
        assert _agree(name, msg), json.dumps(msg)


REPLACEMENTS = [None, True, "x", "settled", 1.5, -1, 0, 2, 1e9, [], {}, [1, 2, 3, 4, 5]]


def test_every_single_mutation_agrees_with_jsonschema(examples):
    """Exhaustive over two real messages of each schema: every node deleted, replaced by
    each of REPLACEMENTS, and every list and object grown by one entry."""
    checked = 0
    for name, msgs in sorted(examples.items()):
        for original in msgs[:2]:
            for path in list(_leaves(original))[1:]:
                variants = [_mutated(original, path, "delete"), _mutated(original, path, "grow", 1)]
                variants += [_mutated(original, path, "replace", v) for v in REPLACEMENTS]
                for msg in variants:
                    if msg is not None:
                        assert _agree(name, msg), (name, json.dumps(msg))
                        checked += 1
    assert checked > 500


def test_unknown_keywords_are_refused():
    with pytest.raises(ValueError, match="pattern"):
        compile_schema({"type": "string", "pattern": "^a"})
    with pytest.raises(ValueError, match="JSON type"):
        compile_schema({"type": "float"})


def test_the_writer_refuses_a_bad_sweep_state_in_one_line(tmp_path, examples):
    good = examples["hsa.SweepState"][0]
    bad = copy.deepcopy(good)
    bad["platform"]["valid_fraction"] = 1.5
    path = tmp_path / "s.mcap"
    with RecordingWriter(path, background_flush=False) as w:
        w.write_sweep_state(good)
        with pytest.raises(RecordingError) as exc:
            w.write_sweep_state(bad)
    msg = str(exc.value)
    assert "\n" not in msg and "platform/valid_fraction" in msg and "maximum" in msg
    assert [s["index"] for s in read_recording(path).sweep_states] == [good["index"]]
