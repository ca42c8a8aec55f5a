"""The Foxglove layout (docs/foxglove/powerbeam-layout.json) against a fresh recording.

Every panel of the layout's tree is configured and every configured panel is placed; every topic
the layout names is in a fresh ``powerbeam run`` recording with the schema the panel needs, and
every message path (``topic.field[index]{key=="k"}.value``, Foxglove's syntax) resolves to values
in the recorded messages. Paths are resolved on the schema the recording embeds, the way Foxglove
reads protobuf: fields with their defaults, a map as a list of ``{key, value}`` entries (the
descriptor's ``*Entry`` messages), so a renamed field, a missing gauge or a wrong rig name fails.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from powerbeam.config import parse_run_config
from powerbeam.launcher import launch

LAYOUT = Path(__file__).parents[1] / "docs" / "foxglove" / "powerbeam-layout.json"
TOPIC = re.compile(r'^(?:"((?:[^"\\]|\\.)*)"|([a-zA-Z0-9_/-]+))')
PART = re.compile(r'\.([a-zA-Z0-9_-]+)|\[(-?\d+)\]|\[(:)\]|\{([a-zA-Z0-9_]+)==(?:"([^"]*)"|(-?[\d.]+))\}')


def plain(message) -> dict:
    """A protobuf message as Foxglove sees it: every field (defaults too), maps as lists of {key, value}."""
    out = {}
    for field in message.DESCRIPTOR.fields:
        value = getattr(message, field.name)
        if field.message_type is not None and field.message_type.GetOptions().map_entry:
            out[field.name] = [{"key": k, "value": plain(v) if hasattr(v, "DESCRIPTOR") else v}
                               for k, v in value.items()]
        elif field.is_repeated:
            out[field.name] = [plain(v) if field.message_type is not None else v for v in value]
        elif field.message_type is not None:
            out[field.name] = plain(value)
        else:
            out[field.name] = value
    return out


def split(path: str) -> tuple[str, list[tuple]]:
    match = TOPIC.match(path)
    assert match, f"not a message path: {path}"
    topic = match.group(1) if match.group(1) is not None else match.group(2)
    rest, parts = path[match.end():], []
    while rest:
        part = PART.match(rest)
        assert part, f"cannot parse {rest!r} in {path}"
        parts.append(part.groups())
        rest = rest[part.end():]
    return topic, parts


def resolve(value, parts: list[tuple]) -> list:
    """The values a path's parts pick out of one decoded message (empty: nothing there)."""
    values = [value]
    for name, index, whole, key, text, number in parts:
        picked = []
        for v in values:
            if name is not None:
                if not isinstance(v, dict) or name not in v:
                    return []
                picked.append(v[name])
            elif index is not None:
                if isinstance(v, list) and -len(v) <= int(index) < len(v):
                    picked.append(v[int(index)])
            elif whole is not None:
                picked.extend(v if isinstance(v, list) else [])
            else:
                wanted = text if text is not None else float(number)
                if isinstance(v, dict) and v.get(key) == wanted:
                    picked.append(v)
        values = picked
    return values


def panels(tree) -> set[str]:
    return {tree} if isinstance(tree, str) else panels(tree["first"]) | panels(tree["second"])


def layout_paths(layout: dict) -> list[tuple[str, str]]:
    """(panel id, message path or topic) of every topic and path the layout names."""
    out = []
    for panel, config in layout["configById"].items():
        if "imageMode" in config:
            out.append((panel, config["imageMode"]["imageTopic"]))
        out.extend((panel, p["value"]) for p in config.get("paths", []))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> dict[str, tuple[str, list[dict]]]:
    """topic -> (schema name, decoded messages) of a fresh ``powerbeam run``: SPGD iterating, then holding."""
    tmp = tmp_path_factory.mktemp("foxglove")
    path = tmp / "run.mcap"
    launch(parse_run_config({"seed": 2, "controller": {"exchanges": 1500, "settings": {"hold_after": 800}},
                             "recorder": {"out": str(path)}}), workdir=str(tmp / "logs"))
    topics: dict[str, tuple[str, list[dict]]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        protobuf = [c.topic for c in reader.get_summary().channels.values() if c.message_encoding == "protobuf"]
        for schema, channel, _message, decoded in reader.iter_decoded_messages(topics=protobuf):
            topics.setdefault(channel.topic, (schema.name, []))[1].append(plain(decoded))
    return topics


def test_the_layout_places_every_panel_it_configures() -> None:
    layout = json.loads(LAYOUT.read_text())
    assert panels(layout["layout"]) == set(layout["configById"])
    kinds = {panel.split("!")[0] for panel in layout["configById"]}
    assert {"Image", "Plot", "StateTransitions"} <= kinds


@pytest.mark.hil
def test_every_topic_and_field_of_the_layout_is_in_a_fresh_recording(recording) -> None:
    layout = json.loads(LAYOUT.read_text())
    named = layout_paths(layout)
    assert len(named) >= 7
    for panel, path in named:
        topic, parts = split(path)
        assert topic in recording, f"{panel}: topic {topic} is not in the recording ({sorted(recording)})"
        schema, messages = recording[topic]
        if panel.startswith("Image"):
            assert schema == "foxglove.RawImage" and not parts
            continue
        values = [v for m in messages for v in resolve(m, parts)]
        assert values, f"{panel}: {path} resolves to nothing in {len(messages)} {schema} messages"
        if panel.startswith("Plot"):
            assert all(isinstance(v, int | float) for v in values), f"{panel}: {path} is not numeric"
    phases = [v for _panel, path in named if path.endswith(".phase")
              for m in recording[split(path)[0]][1] for v in resolve(m, split(path)[1])]
    assert {"iterate", "hold"} <= set(phases), "the phase panel must show the switch from iterate to hold"


def test_the_path_reader_rejects_what_foxglove_would_not_find() -> None:
    message = {"gauges": [{"key": "rtt_p50_us", "value": 1.5}], "control": [0.1, 0.2], "phase": "run"}
    assert resolve(message, split('t/x.gauges[:]{key=="rtt_p50_us"}.value')[1]) == [1.5]
    assert resolve(message, split('t/x.gauges[:]{key=="rtt_p90_us"}.value')[1]) == []
    assert resolve(message, split("t/x.control[1]")[1]) == [0.2]
    assert resolve(message, split("t/x.control[2]")[1]) == []
    assert resolve(message, split("t/x.state")[1]) == []
    assert split('"powerbeam/sim/frame".metric') == ("powerbeam/sim/frame", [("metric", None, None, None, None, None)])
