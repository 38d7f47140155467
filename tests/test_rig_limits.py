"""Limits a campaign cannot loosen: the rig config's [limits] (drivers.calibration.RigLimits) hold
against the campaign's [safety] and steps before anything runs; criteria that cannot mean anything
are refused when the campaign loads. Each refusal is one line naming the campaign's key (and the
rig's limit), exit code 2, and no run folder."""

import re

import pytest

from drivers.calibration import RIGS_DIR, SIM_RIG, load_rig_config
from plant.parameters import ParameterError
from vdlm_hil.cli import main
from vdlm_hil.run.campaign import CampaignError, check_rig_limits, load_campaign

CAMPAIGN = """
[campaign]
name = "limits"
[controller]
kp_per_m = 50.0
ki_per_m_s = 1000.0
[safety]
{safety}
[safe_state]
{safe_state}
[[step]]
name = "hold"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = 1.0
[[step]]
name = "move"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 0.5
duration_s = 1.0
{move}
"""


def write(tmp_path, safety="", move="settling_time_s = 0.15", safe_state=""):
    path = tmp_path / "c.toml"
    path.write_text(CAMPAIGN.format(safety=safety, move=move, safe_state=safe_state))
    return path


def refused(tmp_path, capsys, path, *extra):
    """`vdlm-hil run` on the campaign: exit 2, one line on stderr (returned), no log folder."""
    out = tmp_path / "logs"
    assert main(["run", str(path), "--out", str(out), "--quiet", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert not out.exists()  # nothing ran: no run folder, not even the log folder
    return err[0]


SIM_LIMITS = f"the rig's limit ({SIM_RIG} [limits])"


@pytest.mark.parametrize("safety, said", [
    ("stale_periods = 300", "[safety] stale_periods = 300 (0.3 s at period_s = 0.001 s): beyond "
                            f"max_sensor_silence_s = 0.02 s, {SIM_LIMITS}"),
    ("max_actuator_pressure_pa = 25e6", "[safety] max_actuator_pressure_pa = 2.5e+07 Pa: beyond "
                                        f"transducer_range_pa = 2.07856e+07 Pa, {SIM_LIMITS}"),
    ("position_margin_m = 0.01", f"[safety] position_margin_m = 0.01 m: beyond max_position_margin_m = 0.003 m, {SIM_LIMITS}"),
    ("overrun_budget = 400", "[safety] overrun_budget = 400 (of 1000 periods within overrun_window_s = 1 s): beyond "
                             f"max_overrun_fraction = 0.25 (250 periods), {SIM_LIMITS}"),
    ("overrun_budget = 600\noverrun_window_s = 3.0", "[safety] overrun_window_s = 3 s: beyond max_overrun_window_s = 2 s"),
    ("safe_valve_command = 0.5", "[safety] safe_valve_command = 0.5: beyond ±max_safe_valve_command = 0.05"),
    ("frozen_periods = 500", "[safety] frozen_periods = 500 (0.5 s at period_s = 0.001 s): beyond max_frozen_s = 0.1 s"),
])
def test_safety_beyond_the_rigs_limits_is_refused(tmp_path, capsys, safety, said):
    line = refused(tmp_path, capsys, write(tmp_path, safety))
    assert line.startswith(f"vdlm-hil: {tmp_path / 'c.toml'}: ") and said in line, line


@pytest.mark.parametrize("safety, said", [
    # the values: each would have switched its alarm off
    ("stale_periods = 9223372036854775807", "[safety] stale_periods: must lie in [1, 2000] (the campaign's periods)"),
    ("max_actuator_pressure_pa = 1e30", "[safety] max_actuator_pressure_pa: must lie in (0, 1e8] Pa"),
    ("position_margin_m = 1e6", "[safety] position_margin_m: must lie in [0, 0.1] m"),
    ("overrun_budget = 9223372036854775807", "[safety] overrun_budget: 9223372036854775807 overruns within 1 s can never "
                                             "be exceeded (a loop that cannot keep up overruns at most every other period: 500)"),
    ("foreign_frames_per_period = 1e9", "[safety] foreign_frames_per_period: must lie in [0, 21.3)"),
])
def test_safety_values_that_switch_an_alarm_off_are_refused_at_load(tmp_path, capsys, safety, said):
    with pytest.raises(CampaignError, match=re.escape(said)):
        load_campaign(write(tmp_path, safety))
    assert said in refused(tmp_path, capsys, write(tmp_path, safety))


@pytest.mark.parametrize("move, safe_state, said", [
    ("settling_time_s = 1000", "", "[[step]] 2 ('move') settling_time_s: must lie in (0, duration_s = 1 s)"),
    ("[step.criteria]\nsettle_within_s = 500", "", "criteria: settle_within_s: must lie in (0, duration_s = 1 s)"),
    ("[step.criteria]\nhold_within = 1e9", "", "criteria: hold_within: must lie in (0, 0.5) (a band as wide as the "
                                               "50 ... 100 % range never fails)"),
    ("[step.criteria]\nmean_force_within = 1.5", "", "criteria: mean_force_within: must lie in (0, 1)"),
    ("", "clear_for_s = 12.0", "[safe_state] clear_for_s: 12 s, not shorter than recovery_timeout_s (10 s)"),
    ("", "on_control_lost = \"ignore\"", "[safe_state] on_control_lost: must be one of abort, continue"),
])
def test_criteria_that_cannot_mean_anything_are_refused(tmp_path, capsys, move, safe_state, said):
    path = write(tmp_path, move=move, safe_state=safe_state)
    with pytest.raises(CampaignError, match=re.escape(said)):
        load_campaign(path)
    assert said in refused(tmp_path, capsys, path)


@pytest.mark.parametrize("alarm, said", [
    ("low = 0.0\nhigh = 1.0\nhysteresis = 0.5", "[[safety.alarm]] 1 hysteresis: 0.5, not less than half of high - low (1)"),
    ("high = 1e3\npersistence_s = 2.0", "[[safety.alarm]] 1 persistence_s: must lie in [0, 2) s"),
])
def test_an_extra_alarm_that_could_never_clear_or_trip_is_refused(tmp_path, alarm, said):
    path = write(tmp_path, f'[[safety.alarm]]\nname = "a"\nsignal = "force_n"\n{alarm}')
    with pytest.raises(CampaignError, match=re.escape(said)):
        load_campaign(path)


def test_a_campaign_may_tighten_the_limits(tmp_path):
    """Tighter than the rig: fine; exactly the rig's limits: fine (not beyond)."""
    rig = load_rig_config(SIM_RIG).limits
    tight = write(tmp_path, "stale_periods = 3\nmax_actuator_pressure_pa = 12e6\nposition_margin_m = 0.001\n"
                            "overrun_budget = 10\nsafe_valve_command = 0.0")
    check_rig_limits(load_campaign(tight), rig)
    edge = write(tmp_path, "stale_periods = 20\nmax_actuator_pressure_pa = 20785596.0\nposition_margin_m = 0.003\n"
                           "overrun_budget = 500\noverrun_window_s = 2.0\nsafe_valve_command = -0.05\nfrozen_periods = 100")
    check_rig_limits(load_campaign(edge), rig)
    for name in ("default", "paper_experiment", "faults"):  # the shipped campaigns on both shipped rigs
        for config in ("sim", "prototype"):
            check_rig_limits(load_campaign(name), load_rig_config(config).limits)


def test_a_rig_with_tighter_limits_refuses_a_campaigns_default(tmp_path, capsys):
    """A rig config's own [limits] are what counts: with 10 MPa transducers the campaign's default
    16 MPa over-pressure alarm could never trip, and the run is refused, saying it is the default."""
    rig = tmp_path / "rig.toml"
    rig.write_text(SIM_RIG.read_text().replace("transducer_range_pa = 20785596.0", "transducer_range_pa = 10.1e6", 1))
    line = refused(tmp_path, capsys, write(tmp_path), "--rig-config", str(rig))
    assert ("[safety] max_actuator_pressure_pa = 1.6e+07 Pa (the default: set it in the campaign): beyond "
            f"transducer_range_pa = 1.01e+07 Pa, the rig's limit ({rig} [limits])") in line, line


def test_steps_beyond_the_motors_limits_are_refused(tmp_path, capsys):
    path = write(tmp_path, move="settling_time_s = 0.15").read_text()
    (tmp_path / "p.toml").write_text(path.replace("delta_p_pa = 5e6\ndisplacement = 0.5", "delta_p_pa = 35e6\ndisplacement = 0.5"))
    line = refused(tmp_path, capsys, tmp_path / "p.toml")
    assert "[[step]] 2 ('move') delta_p_pa = 3.5e+07 Pa: beyond max_delta_p_pa = 3.3e+07 Pa" in line, line


@pytest.mark.parametrize("old, new, said", [
    ("max_sensor_silence_s = 0.02", "max_sensor_silence_s = -1", "[limits] max_sensor_silence_s: must lie in (0, 1] s, got -1"),
    ("max_overrun_fraction = 0.25", "max_overrun_fraction = 0.75", "[limits] max_overrun_fraction: must lie in (0, 0.5]"),
    ("max_safe_valve_command = 0.05", "max_safe_valve_command = nan", "[limits] max_safe_valve_command: must lie in [0, 1]"),
    ("max_speed_rpm = 148.0", "max_speed_rpm = 148.0\nmax_fun = 1", "[limits] max_fun: unknown key"),
])
def test_rig_limits_errors_are_one_line(tmp_path, old, new, said):
    rig = tmp_path / "rig.toml"
    text = SIM_RIG.read_text()
    assert old in text
    rig.write_text(text.replace(old, new, 1))
    with pytest.raises(ParameterError) as err:
        load_rig_config(rig)
    assert str(err.value).startswith(f"{rig}: ") and said in str(err.value) and "\n" not in str(err.value)


def test_every_rig_limit_says_where_it_comes_from():
    for path in RIGS_DIR.glob("*.toml"):
        section = re.search(r"^\[limits\]\n(.*?)(?=^\[)", path.read_text(), re.S | re.M)
        assert section, path
        keys = [line for line in section.group(1).splitlines() if re.match(r"^\w+\s*=", line)]
        assert len(keys) == 10, path
        for line in keys:
            assert re.search(r"#\s*(paper|assumed|as rigs/|plant/prototype|\[node\])", line), f"{path.name}: {line!r}"
