"""docs/foxglove-layout.json against the flight-log format (harness.experiment.flightlog).

The layout is Foxglove's layout JSON (configById / globalVariables / userNodes /
playbackConfig / layout, the last a react-mosaic tree of panel ids).  Every
topic a panel names must be one the harness writes (flightlog.TOPICS), and
every Plot message path must name fields of that topic's schema
(flightlog.schema_of), so a renamed topic or field breaks this test rather
than leaving an empty plot.  Files only: no simulation.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from harness.experiment import flightlog
from harness.experiment.flightlog import TOPICS, schema_of

LAYOUT_PATH = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"
FRAMES = {flightlog.WORLD, flightlog.BODY, flightlog.BODY_EST, flightlog.CAMERA}
KNOWN_PANEL_TYPES = {"Image", "3D", "Plot", "RawMessages"}

_TOPIC_RE = re.compile(r"^(/[^.\[{]+)(.*)$")
_STEP_RE = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def split_path(path: str) -> tuple[str, list[str | int]]:
    """A message path `/topic.a.b[0]` as ("/topic", ["a", "b", 0]).  Only the
    plain field / index syntax is accepted (no filters, slices or variables)."""
    m = _TOPIC_RE.match(path)
    if not m:
        raise ValueError(f"{path!r}: no topic (a message path starts with '/')")
    topic, rest = m.group(1), m.group(2)
    steps: list[str | int] = []
    pos = 0
    while pos < len(rest):
        s = _STEP_RE.match(rest, pos)
        if not s:
            raise ValueError(f"{path!r}: cannot parse {rest[pos:]!r}")
        steps.append(s.group(1) if s.group(1) is not None else int(s.group(2)))
        pos = s.end()
    return topic, steps


def path_problem(path: str) -> str | None:
    """Why `path` does not name a numeric field the harness writes (None if it does)."""
    try:
        topic, steps = split_path(path)
    except ValueError as e:
        return str(e)
    if topic not in TOPICS:
        return f"{path!r}: topic {topic!r} is not in flightlog.TOPICS"
    if not steps or not isinstance(steps[0], str):
        return f"{path!r}: no field after the topic"
    node = schema_of(TOPICS[topic])
    walked = topic
    for step in steps:
        if isinstance(step, str):
            props = node.get("properties")
            if props is None:
                return f"{path!r}: {walked} has no fields (type {node.get('type')!r})"
            if step not in props:
                return f"{path!r}: {walked} has no field {step!r} (fields: {sorted(props)})"
            node = props[step]
            walked += f".{step}"
        else:
            if node.get("type") != "array":
                return f"{path!r}: {walked} is not an array (type {node.get('type')!r})"
            n = node.get("maxItems")
            if n is not None and step >= n:
                return f"{path!r}: index {step} out of range for {walked} ({n} items)"
            node = node.get("items", {})
            walked += f"[{step}]"
    if node.get("type") not in ("number", "integer", "boolean"):
        return f"{path!r}: {walked} is not a number to plot (type {node.get('type')!r})"
    return None


def mosaic_leaves(node) -> list[str]:
    """Panel ids of a react-mosaic tree (a string, or a split with first/second)."""
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict), f"mosaic node is neither an id nor a split: {node!r}"
    assert node.get("direction") in ("row", "column"), f"split without row/column direction: {node!r}"
    pct = node.get("splitPercentage", 50)
    assert isinstance(pct, (int, float)) and 0 < pct < 100, f"splitPercentage {pct!r} not in (0, 100)"
    assert "first" in node and "second" in node, f"split without first/second: {sorted(node)}"
    return mosaic_leaves(node["first"]) + mosaic_leaves(node["second"])


def panel_type(panel_id: str) -> str:
    return panel_id.split("!", 1)[0]


def panel_topics(panel_id: str, cfg: dict) -> list[tuple[str, str]]:
    """(topic, where) for every topic the panel refers to."""
    kind, out = panel_type(panel_id), []
    mode = cfg.get("imageMode") or {}
    if mode.get("imageTopic"):
        out.append((mode["imageTopic"], "imageMode.imageTopic"))
    if mode.get("calibrationTopic"):
        out.append((mode["calibrationTopic"], "imageMode.calibrationTopic"))
    for t in mode.get("annotations") or {}:
        out.append((t, "imageMode.annotations"))
    for t in cfg.get("topics") or {}:
        out.append((t, "topics"))
    for p in cfg.get("paths") or []:
        out.append((split_path(p["value"])[0], f"paths {p['value']!r}"))
    if cfg.get("xAxisPath"):
        out.append((split_path(cfg["xAxisPath"]["value"])[0], "xAxisPath"))
    if kind == "RawMessages" and cfg.get("topicPath"):
        out.append((split_path(cfg["topicPath"])[0], "topicPath"))
    return out


@pytest.fixture(scope="module")
def layout() -> dict:
    text = LAYOUT_PATH.read_text()
    data = json.loads(text)           # fails the test if the file is not JSON
    assert isinstance(data, dict)
    return data


def _panels(layout, kind):
    return {pid: cfg for pid, cfg in layout["configById"].items() if panel_type(pid) == kind}


def test_top_level_keys(layout):
    for key, typ in (("configById", dict), ("globalVariables", dict), ("userNodes", dict),
                     ("playbackConfig", dict), ("layout", (dict, str))):
        assert isinstance(layout.get(key), typ), f"top-level {key!r} missing or not a {typ}"
    assert layout["playbackConfig"].get("speed", 1) > 0


def test_mosaic_and_config_by_id_match(layout):
    leaves = mosaic_leaves(layout["layout"])
    assert len(leaves) == len(set(leaves)), f"a panel id appears twice in the layout tree: {leaves}"
    in_tree, configured = set(leaves), set(layout["configById"])
    assert in_tree - configured == set(), f"panels in the layout tree without a config: {sorted(in_tree - configured)}"
    assert configured - in_tree == set(), f"configs of panels not in the layout tree: {sorted(configured - in_tree)}"
    for pid in leaves:
        assert re.fullmatch(r"[A-Za-z0-9]+![A-Za-z0-9]+", pid), f"panel id {pid!r} is not Type!id"
        assert panel_type(pid) in KNOWN_PANEL_TYPES, f"panel {pid!r} of unexpected type"


def test_every_topic_is_one_the_harness_writes(layout):
    refs = [(pid, t, where) for pid, cfg in layout["configById"].items() for t, where in panel_topics(pid, cfg)]
    assert refs, "no panel refers to any topic"
    bad = [f"{pid} {where}: {t}" for pid, t, where in refs if t not in TOPICS]
    assert not bad, "topics not in flightlog.TOPICS:\n" + "\n".join(bad)


def test_plot_paths_match_the_schemas(layout):
    plots = _panels(layout, "Plot")
    assert len(plots) >= 5, f"expected the velocity, position, altitude, flow and attitude plots, got {sorted(plots)}"
    problems = []
    for pid, cfg in plots.items():
        assert cfg.get("paths"), f"{pid}: no paths"
        for p in cfg["paths"]:
            assert p.get("timestampMethod") in ("receiveTime", "headerStamp"), f"{pid} {p['value']}: timestampMethod"
            why = path_problem(p["value"])
            if why:
                problems.append(f"{pid}: {why}")
    assert not problems, "\n".join(problems)


def test_plots_compare_estimates_with_truth(layout):
    values = {p["value"] for cfg in _panels(layout, "Plot").values() for p in cfg["paths"]}
    for need in ("/estimate/velocity.v[0]", "/truth/velocity.v[0]", "/estimate/velocity.v[1]", "/truth/velocity.v[1]",
                 "/estimate/position.p[0]", "/truth/pose.pose.position.x",
                 "/estimate/position.p[1]", "/truth/pose.pose.position.y",
                 "/estimate/altitude.h", "/sonar/filter.range", "/sonar/filter.h", "/truth/pose.pose.position.z",
                 "/flow/filter.raw_px[0]", "/flow/filter.filtered_px[0]", "/flow/filter.raw_px[1]",
                 "/flow/filter.filtered_px[1]", "/flow/filter.quality",
                 "/estimate/attitude.rpy[0]", "/estimate/attitude.rpy_true[0]",
                 "/estimate/attitude.rpy[1]", "/estimate/attitude.rpy_true[1]"):
        assert need in values, f"no plot shows {need}"


def test_image_panel(layout):
    images = _panels(layout, "Image")
    assert len(images) == 1, sorted(images)
    mode = next(iter(images.values()))["imageMode"]
    assert TOPICS[mode["imageTopic"]].schema == "foxglove.RawImage"
    ann = mode.get("annotations") or {}
    assert "/camera/annotations" in ann and ann["/camera/annotations"].get("visible") is True
    for t in ann:
        assert TOPICS[t].schema == "foxglove.ImageAnnotations", f"{t} is not an annotation topic"


def test_3d_panel(layout):
    panels = _panels(layout, "3D")
    assert len(panels) == 1, sorted(panels)
    cfg = next(iter(panels.values()))
    assert cfg["followTf"] == flightlog.BODY
    assert cfg.get("followMode", "follow-pose") in ("follow-pose", "follow-position", "follow-none")
    topics = cfg["topics"]
    for t in ("/tf", "/scene", "/truth/pose", "/estimate/pose"):
        assert topics.get(t, {}).get("visible") is True, f"3D panel does not show {t}"
    drawable = {"foxglove.FrameTransform", "foxglove.SceneUpdate", "foxglove.PoseInFrame"}
    for t in topics:
        assert TOPICS[t].schema in drawable, f"3D topic {t} ({TOPICS[t].schema}) is not one the 3D panel draws"
    for key in cfg.get("transforms") or {}:
        assert key.startswith("frame:") and key[len("frame:"):] in FRAMES, f"unknown frame setting {key!r}"
    # the frame it follows is one the recording publishes on /tf, rooted at world
    assert flightlog.WORLD in FRAMES and cfg["followTf"] in FRAMES


@pytest.mark.parametrize("path, fragment", [
    ("/estimate/velocity.vx", "no field 'vx'"),                  # a field the schema does not have
    ("/estimate/velocity.v[2]", "out of range"),                  # VelocityXY is 2-D
    ("/truth/pose.pose.position.w", "no field 'w'"),              # nested walk
    ("/truth/pose.pose.position", "not a number"),                # an object, not a value
    ("/estimates/velocity.v[0]", "not in flightlog.TOPICS"),      # a topic the harness does not write
    ("/flow/filter", "no field after the topic"),
    ("/flow/filter.raw_px{x==1}", "cannot parse"),
])
def test_checker_rejects_bad_paths(path, fragment):
    why = path_problem(path)
    assert why is not None and fragment in why, (path, why)


def test_checker_accepts_good_paths():
    for path in ("/estimate/velocity.v[0]", "/truth/velocity.v[2]", "/truth/pose.pose.position.x",
                 "/sonar/filter.range", "/estimate/attitude.rpy_true[1]", "/status.failed"):
        assert path_problem(path) is None, (path, path_problem(path))
