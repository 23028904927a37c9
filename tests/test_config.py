"""Scenario loading: includes, overrides, design expansion, and bad input that
ends in one clear line and exit code 2 (never a traceback)."""

import pytest

from harness import paths, scenario
from harness.scenario import reference, schema


from scenario_cli import HARNESS, harness, write  # noqa: F401


@pytest.mark.parametrize("body,key,allowed", [
    ("[vehicle]\nmass_kg = -1.0\n", "vehicle.mass_kg", "(0.2, 10] kg"),
    ("[flight]\naltitude_setpoint_m = -0.5\n", "flight.altitude_setpoint_m", "(0, 10] m"),
    ("[sonar]\ntemperature_c = nan\n", "sonar.temperature_c", "[-40, 60] degC"),
    ('[wind]\nmean_speed_mps = "fast"\n', "wind.mean_speed_mps", "[0, 30] m/s"),
    ("[sonar]\nbeam_angle = 3.0\n", "sonar.beam_angle", "allowed here: assumed_temperature_c"),
    ("rollouts = 0\n", "rollouts", "[1, 1000000]"),
    ("[sonar]\nrate_hz = 60\n", "sonar.rate_hz", "must divide sim.physics_hz=500"),
    ('[design.random]\nn = 4\nranges = { "wind.mean_speed_mps" = [3.0, 1.0] }\n', "design.random",
     "ranges.wind.mean_speed_mps: must be [low, high] with low < high"),
    ('[design.random]\nmethod = "halton"\nn = 4\nranges = { "wind.mean_speed_mps" = [0.0, 1.0] }\n',
     "design.random.method", "'sobol' or 'lhs'"),
    ('[design.random]\nn = 4\nranges = { "wind.mean_speed_mps" = [0.0, 40.0] }\n', "wind.mean_speed_mps", "[0, 30] m/s"),
])
def test_bad_scenario_is_one_line_and_exit_2(tmp_path, root, body, key, allowed):
    p = write(tmp_path, body)
    r = harness("validate", str(p), cwd=root)
    assert r.returncode == 2
    err = r.stderr.strip()
    assert "\n" not in err and "Traceback" not in err
    assert str(p) in err and key in err and allowed in err, err


def test_bad_override_names_the_override(tmp_path, root):
    p = write(tmp_path, "")
    r = harness("run", str(p), "--set", "imu.noise_scale=-3", cwd=root)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("harness: error: --set imu.noise_scale")
    assert "[0, 1000]" in r.stderr and "Traceback" not in r.stderr


def test_missing_gains_file_is_an_error(tmp_path, root):
    p = tmp_path / "s.toml"
    p.write_text('name = "no_gains"\n')
    r = harness("validate", str(p), cwd=root)
    assert r.returncode == 2 and "gains" in r.stderr and "Traceback" not in r.stderr


def test_missing_include_and_bad_toml(tmp_path, root):
    p = tmp_path / "a.toml"
    p.write_text('include = ["nope.toml"]\n')
    r = harness("validate", str(p), cwd=root)
    assert r.returncode == 2 and "nope.toml: file not found" in r.stderr
    p.write_text("this is = = not toml\n")
    r = harness("validate", str(p), cwd=root)
    assert r.returncode == 2 and "not valid TOML" in r.stderr


def test_include_override_and_set(tmp_path):
    p = write(tmp_path, "[gains.rate_loop]\nkp = [1.0, 2.0, 3.0]\n")
    sc = scenario.load(p, ["gains.altitude_kf.gate_sigma=7", "wind.mean_speed_mps=2"]).spec
    assert sc.gains.rate_loop.kp == [1.0, 2.0, 3.0]            # file over its include
    assert sc.gains.altitude_kf.gate_sigma == 7.0               # --set over both
    assert sc.gains.attitude_filter.kp == 1.0                   # untouched include value
    assert sc.wind.mean_speed_mps == 2.0


def test_design_grid_and_cases(tmp_path):
    p = write(tmp_path, """
[design]
grid = { "wind.mean_speed_mps" = [0.0, 2.0, 4.0] }
[[design.cases]]
name = "warm"
set = { "sonar.temperature_c" = 30.0 }
[[design.cases]]
name = "cold"
set = { "sonar.temperature_c" = -10.0 }
""")
    scn = scenario.load(p)
    conds = scn.conditions
    assert len(conds) == 6
    vals = [(c["case"], c["wind.mean_speed_mps"]) for c, _ in conds]
    assert vals[0] == ("warm", 0.0) and vals[-1] == ("cold", 4.0)
    assert conds[-1][1].sonar.temperature_c == -10.0 and conds[-1][1].wind.mean_speed_mps == 4.0


def test_design_value_out_of_range_is_reported(tmp_path):
    p = write(tmp_path, '[design]\ngrid = { "wind.mean_speed_mps" = [1.0, -2.0] }\n')
    scn = scenario.load(p)
    with pytest.raises(scenario.ScenarioError, match=r"wind.mean_speed_mps.*allowed \[0, 30\]"):
        scn.conditions


def test_shipped_scenarios_validate(root):
    r = harness("list", cwd=root)
    assert r.returncode == 0 and "invalid" not in r.stdout
    assert "hover" in r.stdout and "smoke" in r.stdout


def test_missing_texture_file_is_one_line(tmp_path, root):
    p = write(tmp_path, '[floor]\ntexture = "no/such/floor.png"\n')
    r = harness("validate", str(p), cwd=root)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "floor.texture" in r.stderr and "no/such/floor.png" in r.stderr and "gravel" in r.stderr


def test_unreadable_texture_file_is_one_line(tmp_path, root):
    bad = tmp_path / "floor.png"
    bad.write_text("not an image")
    p = write(tmp_path, f'[floor]\ntexture = "{bad}"\n[estimator]\nvariant = "paper"\n')
    r = harness("run", str(p), "--set", "rollouts=1", "--set", "sim.duration_s=0.5", "--set", "flight.hold_start_s=0.1", cwd=root)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "floor.png" in r.stderr and "unreadable" in r.stderr


@pytest.mark.parametrize("method", ["sobol", "lhs"])
def test_random_design_is_space_filling_seeded_and_crossed(tmp_path, method):
    p = write(tmp_path, f"""
[[design.cases]]
name = "a"
[[design.cases]]
name = "b"
[design.random]
method = "{method}"
n = 16
seed = 3
ranges = {{ "wind.mean_speed_mps" = [0.0, 6.0], "flight.altitude_setpoint_m" = [0.3, 3.0] }}
""")
    scn = scenario.load(p)
    conds = scn.conditions
    assert len(conds) == 32 and [v["case"] for v, _ in conds] == ["a"] * 16 + ["b"] * 16
    w = [c.wind.mean_speed_mps for _, c in conds[:16]]
    h = [c.flight.altitude_setpoint_m for _, c in conds[:16]]
    # Each of 16 equal strata of each axis holds exactly one point (Latin
    # hypercube by construction; a scrambled Sobol net of 16 = 2^4 points too).
    for x, lo, hi in ((w, 0.0, 6.0), (h, 0.3, 3.0)):
        assert sorted(int((v - lo) / (hi - lo) * 16) for v in x) == list(range(16))
    assert [c.wind.mean_speed_mps for _, c in conds[16:]] == w          # the same points for every case
    again = scenario.load(p).conditions
    assert [v for v, _ in again] == [v for v, _ in conds]             # seeded
    other = scenario.load(p, ["design.random.seed=4"]).conditions
    assert [v for v, _ in other] != [v for v, _ in conds]


def test_reference_page_is_current(root):
    """docs/scenario-reference.md is generated from the schema (`make docs`)."""
    page = (root / "docs" / "scenario-reference.md").read_text()
    assert page == reference.reference_markdown() + "\n", "run `make docs` and commit docs/scenario-reference.md"
    for key in ("`sonar.spike_prob`", "`camera.people[].radius_m`", "`design.random.method`", "`gains.flow.q_px`"):
        assert key in page


def test_duplicated_facts_have_one_home():
    """Texture kinds (harness.world.textures), the sonar mount (the MJCF) and the rest
    height (sim.rest_height_m) are each stated once; what reads them agrees."""
    import jax.numpy as jnp
    import numpy as np
    from harness.engine import params, sim
    from harness.world import textures, vehicle
    for kind in textures.KINDS:
        assert schema.Floor(texture=kind).texture == kind and kind in schema.Floor.model_fields["texture"].description
    assert paths.MJCF_PATH == vehicle.MJCF_PATH
    geo = vehicle.geometry(vehicle.load_mjmodel(500))
    sonar = np.asarray(geo.sonar_pos_b)
    assert sonar[0] == 0.0 and sonar[1] == 0.0                        # the schema's offset is along body -z only
    assert np.float32(schema.Sonar().mount_offset_m) == np.float32(-sonar[2])
    assert schema.Sonar().mount_offset_m == 0.04                     # unchanged by the move
    m = 1.4
    z64 = params.rest_height_m(geo, m)
    z32 = sim.rest_height_m(geo.gear_pos_b[0, 2], jnp.float32(m))
    assert z64 == -float(geo.gear_pos_b[0, 2]) - m * 9.81 / (4 * vehicle.GEAR_K_N_PER_M)
    assert float(z32) == pytest.approx(z64, abs=1e-6)


def test_a_section_makes_its_engine_record():
    """Section.params: same-named fields copied as float32 (bools 1.0/0.0), NAME_deg filling NAME_rad in
    radians, statics kept, given values as they are, the record's defaults used; a field with no
    source, a None, or a given name the record lacks is refused."""
    import math

    import numpy as np
    import pytest as _pytest

    from estimators.struct import pytree, static
    from harness.scenario import fields

    class Sec(fields.Section):
        gain: float = 2.5
        on: bool = True
        angle_deg: float = 30.0
        size_px: int = 7
        maybe_m: float | None = None

    @pytree
    class Rec:
        gain: np.ndarray
        on: np.ndarray
        angle_rad: np.ndarray
        size_px: int = static(1)
        extra: np.ndarray = np.float32(4.0)

    r = Sec().params(Rec)
    assert r.gain.dtype == np.float32 and float(r.gain) == 2.5 and float(r.on) == 1.0
    assert float(r.angle_rad) == np.float32(math.radians(30.0)) and r.size_px == 7 and float(r.extra) == 4.0
    assert float(Sec().params(Rec, gain=np.float32(9.0)).gain) == 9.0

    @pytree
    class Needs:
        missing_x: np.ndarray

    @pytree
    class NeedsMaybe:
        maybe_m: np.ndarray

    with _pytest.raises(TypeError, match="Needs.missing_x: no value"):
        Sec().params(Needs)
    with _pytest.raises(TypeError, match="is None"):
        Sec().params(NeedsMaybe)
    with _pytest.raises(TypeError, match="no fields \\['nope'\\]"):
        Sec().params(Rec, nope=1)
