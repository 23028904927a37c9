"""Bad input that used to slip through (issue 13, item 5): each ends in one
line on stderr, ``harness: error: FILE: KEY.PATH: message``, and exit code 2,
from the real console script.  None of these flies a rollout."""
from pathlib import Path

import pytest

from harness import scenario

from scenario_cli import HARNESS, harness, write  # noqa: F401


def one_error_line(r) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    err = r.stderr.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert err.startswith("harness: error: "), err
    return err


def png(path: Path, size: int = 16) -> Path:
    import cv2
    import numpy as np
    cv2.imwrite(str(path), (np.arange(size * size).reshape(size, size) % 256).astype(np.uint8))
    return path


def test_scenario_file_that_is_not_utf8(tmp_path):
    p = tmp_path / "garbage.toml"
    p.write_bytes(b"name = \"x\"\n\xff\xfe\x00\x81 binary \x9c\xc3\x28\n")
    err = one_error_line(harness("validate", str(p), cwd=tmp_path))
    assert "garbage.toml" in err and "UTF-8" in err, err


def test_included_file_that_is_not_utf8_names_that_file(tmp_path):
    (tmp_path / "inc.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    p = tmp_path / "s.toml"
    p.write_text('include = ["inc.toml"]\n')
    err = one_error_line(harness("validate", str(p), cwd=tmp_path))
    assert "inc.toml" in err and "UTF-8" in err, err


def test_empty_design_grid_is_refused(tmp_path):
    p = write(tmp_path, '[design]\ngrid = { "wind.mean_speed_mps" = [] }\n')
    err = one_error_line(harness("validate", str(p), cwd=tmp_path))
    assert str(p) in err and "design.grid.wind.mean_speed_mps" in err and "got []" in err, err


def test_empty_design_grid_from_set_names_the_override(tmp_path):
    p = write(tmp_path, "")
    err = one_error_line(harness("validate", str(p), "--set", "design.grid={ 'wind.mean_speed_mps' = [] }", cwd=tmp_path))
    assert "--set design.grid" in err and "design.grid.wind.mean_speed_mps" in err, err


def test_validate_refuses_a_texture_that_is_not_an_image(tmp_path):
    """What `run` refuses before flying, `validate` refuses too (the check is in config)."""
    (tmp_path / "floor.png").write_text("not an image")
    p = write(tmp_path, '[floor]\ntexture = "floor.png"\n[estimator]\nvariant = "paper"\n')
    for cmd in ("validate", "run"):
        err = one_error_line(harness(cmd, str(p), cwd=tmp_path))
        assert f"{p}: floor.texture: " in err and "floor.png" in err and "unreadable as an image" in err, err
        assert "floor.floor" not in err
    # a sweep refuses it before writing any batch
    out = tmp_path / "run"
    err = one_error_line(harness("sweep", str(p), "--out", str(out), cwd=tmp_path))
    assert "floor.texture" in err and not list(out.glob("results/*.parquet"))


def test_validate_refuses_a_bad_texture_in_a_design_case(tmp_path):
    (tmp_path / "bad.png").write_text("not an image")
    p = write(tmp_path, '[[design.cases]]\nname = "a"\nset = { "floor.texture" = "bad.png" }\n')
    err = one_error_line(harness("validate", str(p), cwd=tmp_path))
    assert str(p) in err and "floor.texture" in err and "bad.png" in err and "unreadable as an image" in err, err


def test_missing_texture_names_the_key_once_and_the_resolved_path(tmp_path):
    p = write(tmp_path, '[floor]\ntexture = "no/such/floor.png"\n')
    err = one_error_line(harness("validate", str(p), cwd=tmp_path.parent))
    assert f"{p}: floor.texture: " in err and "floor.floor" not in err, err
    assert str(tmp_path / "no" / "such" / "floor.png") in err and "gravel" in err, err


def test_texture_paths_are_relative_to_the_file_that_names_them(tmp_path, root):
    sub = tmp_path / "scen"
    (sub / "inc").mkdir(parents=True)
    png(sub / "top.png")
    png(sub / "inc" / "inner.png")
    (sub / "inc" / "floor.toml").write_text('[floor]\ntexture = "inner.png"\n')
    p = write(sub, 'include = ["gains/default.toml", "inc/floor.toml"]\n')
    p.write_text(p.read_text().replace('include = ["gains/default.toml"]\n', "", 1))
    # an included file's path: relative to the included file (run from elsewhere)
    r = harness("validate", str(p), cwd=root)
    assert r.returncode == 0, r.stderr
    sc = scenario.load(p).spec
    assert Path(sc.floor.texture) == sub / "inc" / "inner.png"
    # the scenario's own path: relative to the scenario file, in [floor] and in a design
    q = write(sub, '[floor]\ntexture = "top.png"\n[design]\ngrid = { "floor.texture" = ["top.png", "inc/inner.png", "checker"] }\n',
              name="q.toml")
    scn = scenario.load(q)
    sc = scn.spec
    assert Path(sc.floor.texture) == sub / "top.png"
    got = [c.floor.texture for _, c in scn.conditions]
    assert [Path(t) for t in got[:2]] == [sub / "top.png", sub / "inc" / "inner.png"] and got[2] == "checker"
    # a --set path: relative to the working directory
    r = harness("validate", str(q), "--set", "floor.texture=inc/inner.png", cwd=sub)
    assert r.returncode == 0, r.stderr
    err = one_error_line(harness("validate", str(q), "--set", "floor.texture=inc/inner.png", cwd=root))
    assert err.startswith(f"harness: error: --set floor.texture (on {q}): floor.texture: "), err
    assert str(root / "inc" / "inner.png") in err


def test_texture_path_error_from_set_names_the_override(tmp_path):
    p = write(tmp_path, "")
    err = one_error_line(harness("validate", str(p), "--set", "floor.texture=nope.png", cwd=tmp_path))
    assert err.startswith(f"harness: error: --set floor.texture (on {p}): floor.texture: "), err


@pytest.mark.parametrize("sets,key", [
    (["sonar.min_range_m=4.5"], "sonar.min_range_m"),                    # a section's check
    (["sonar.rate_hz=60"], "sonar.rate_hz"),                              # the scenario's check
    (["sim.physics_hz=400"], "sim.physics_hz"),                           # the other field of the check
    (["sim.duration_s=5"], "sim.duration_s"),                              # hold_start_s must be below it
])
def test_cross_field_check_failed_by_a_set_names_the_override(tmp_path, sets, key):
    p = write(tmp_path, "[flight]\nhold_start_s = 6.0\n[sim]\nduration_s = 10.0\n[sonar]\nrate_hz = 50\n[camera]\nrate_hz = 100\n")
    args = ["validate", str(p)] + [x for s in sets for x in ("--set", s)]
    err = one_error_line(harness(*args, cwd=tmp_path))
    assert err.startswith(f"harness: error: --set {key} (on {p}): "), err


def test_cross_field_check_failed_by_the_file_names_the_file(tmp_path):
    p = write(tmp_path, "[sonar]\nrate_hz = 60\n")
    err = one_error_line(harness("validate", str(p), "--set", "wind.mean_speed_mps=1", cwd=tmp_path))
    assert err.startswith(f"harness: error: {p}: sonar.rate_hz: must divide sim.physics_hz=500"), err


def test_integral_float_for_an_int_field_is_accepted(tmp_path):
    p = write(tmp_path, "[sim]\nphysics_hz = 500.0\n[sonar]\nrate_hz = 50.0\n[output]\ntrace_rollouts = [0.0, 1.0]\n"
                        "[flight]\naltitude_setpoint_m = 1\n")
    r = harness("validate", str(p), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    sc = scenario.load(p, ["rollouts=4.0"]).spec
    assert type(sc.sim.physics_hz) is int and sc.sim.physics_hz == 500 and sc.rollouts == 4
    assert sc.output.trace_rollouts == [0, 1] and all(type(i) is int for i in sc.output.trace_rollouts)


@pytest.mark.parametrize("body,sets,key,where", [
    ("[sim]\nphysics_hz = 500.5\n", [], "sim.physics_hz", "file"),
    ("", ["sim.physics_hz=500.5"], "sim.physics_hz", "set"),
    ("[output]\ntrace_rollouts = [0.5]\n", [], "output.trace_rollouts.0", "file"),
    ("[sim]\nphysics_hz = true\n", [], "sim.physics_hz", "file"),
])
def test_non_integral_value_for_an_int_field_is_refused(tmp_path, body, sets, key, where):
    p = write(tmp_path, body)
    args = ["validate", str(p)] + [x for s in sets for x in ("--set", s)]
    err = one_error_line(harness(*args, cwd=tmp_path))
    src = f"--set {key} (on {p})" if where == "set" else str(p)
    assert err.startswith(f"harness: error: {src}: {key}: "), err
    if "true" not in body:
        assert "whole number" in err and ("got 0.5" in err or "got 500.5" in err), err
    if key == "sim.physics_hz":
        assert "allowed [100, 2000]" in err, err


@pytest.mark.parametrize("sets,named", [
    (["estimator.variant=paper", "flow.region_px=200"], "flow.region_px"),
    (["estimator.variant=ekf", "camera.binning=16"], "camera.binning"),
])
def test_flow_region_larger_than_the_image_is_refused_before_flying(tmp_path, sets, named):
    """run used to end in an IndexError traceback after compiling; validate accepted it."""
    p = write(tmp_path, "")
    for cmd in ("validate", "run"):
        err = one_error_line(harness(cmd, str(p), *[x for s in sets for x in ("--set", s)], cwd=tmp_path))
        assert err.startswith(f"harness: error: --set {named} (on {p}): flow.region_px: no region of "), err
    # the oracle flies no camera, so its flow settings are not checked
    r = harness("validate", str(p), "--set", "flow.region_px=200", cwd=tmp_path)
    assert r.returncode == 0, r.stderr


def test_flow_region_count_matches_the_flow_sensor():
    from estimators import flow
    for H, W in ((120, 188), (30, 47), (1, 1), (10, 10), (11, 40)):
        for r in (8, 9, 30, 200):
            assert scenario.flow_regions(H, W, r) == len(flow.region_centres(H, W, r)), (H, W, r)


def test_the_moved_cli_package_says_where_it_went():
    """`python -m harness_cli.gate learn` (the old spelling) exits 2 with one line naming the new one."""
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "harness_cli.gate", "learn", "a=b"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "python -m harness.apps.gate learn" in r.stderr
