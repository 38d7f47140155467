"""Campaign files: the shipped ones load; a bad file is one line naming the file, the step and the
key, exit code 2, and no run folder."""

import subprocess
import sys

import pytest

from vdlm_hil.run.campaign import CAMPAIGNS_DIR, DEFAULT_CAMPAIGN, CampaignError, load_campaign
from vdlm_hil.cli import main

GOOD = """
[campaign]
name = "t"
[controller]
kp_per_m = 50.0
ki_per_m_s = 1000.0
[[step]]
name = "hold"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 1.0
duration_s = 0.5
[[step]]
name = "move"
speed_rpm = 40.0
delta_p_pa = 5e6
displacement = 0.5
settling_time_s = 0.15
duration_s = 0.5
[step.criteria]
settle_within_s = 0.3
hold_within = 0.005
"""


def test_shipped_campaigns_load():
    c = load_campaign(DEFAULT_CAMPAIGN)
    assert c.name == "default" and c.period_s == 1e-3 and len(c.steps) == 5
    assert c.duration_s < 10.0  # simulated seconds: a few seconds of wall time
    assert [s.moves for s in c.steps] == [False, True, False, True, False]
    assert c.steps[1].previous_displacement == 1.0 and c.steps[1].hold_start_s == 0.25
    paper = load_campaign(CAMPAIGNS_DIR / "paper_experiment.toml")
    assert paper.steps[0].speed_rpm == 40.0 and not paper.steps[0].moves
    assert {s.displacement for s in paper.steps[1:]} == {0.5, 1.0} and all(s.moves for s in paper.steps[1:])


def test_good_text_loads(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(GOOD)
    c = load_campaign(path)
    assert c.gains.kp_per_m == 50.0 and c.safety.stale_periods == 5 and c.text == GOOD
    assert c.steps[1].settling_time_s == 0.15 and c.steps[1].criteria.hold_within == 0.005


BAD = [
    ("duration_s = 0.5\n[[step]]", "duration_s = -1.0\n[[step]]", "[[step]] 1 ('hold') duration_s: must lie in"),
    ('name = "move"\n', 'name = "move"\nspeed = 3\n', "[[step]] 2 ('move') speed: unknown key"),
    ("displacement = 0.5", "displacement = 0.3", "[[step]] 2 ('move') displacement: must lie in [0.5, 1.0]"),
    ("displacement = 0.5", 'displacement = "half"', "[[step]] 2 ('move') displacement: must be a number"),
    ("kp_per_m = 50.0\n", "", "[controller] kp_per_m: missing"),
    ("ki_per_m_s = 1000.0", "ki_per_m_s = -1.0", "[controller] ki_per_m_s: must lie in [0, 1e+06]"),
    ("hold_within = 0.005", "hold_within = 0.005\nhold_for = 1", "[[step]] 2 ('move') criteria.hold_for: unknown key"),
    ("settle_within_s = 0.3", "settle_within_s = -0.3", "[[step]] 2 ('move') criteria: settle_within_s: must lie in (0, "),
    ('name = "hold"\n', 'name = "hold"\nsettling_time_s = 0.1\n',
     "[[step]] 1 ('hold') settling_time_s: the setpoint does not change"),
    ("[controller]\n", '[[safety.alarm]]\nname = "a"\nsignal = "force_n"\naction = "panic"\n[controller]\n',
     "[[safety.alarm]] 1: alarm 'a': action must be one of"),
    ("[campaign]\n", "[campain]\n", "[campain]: unknown section"),
    ('name = "t"', "name = ", "not valid TOML"),
]


def test_missing_steps(tmp_path):
    path = tmp_path / "none.toml"
    path.write_text(GOOD.split("[[step]]")[0])
    with pytest.raises(CampaignError, match=r"\[\[step\]\]: needs at least one step"):
        load_campaign(path)


def test_run_with_a_bad_campaign_exits_2_and_creates_nothing(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace("duration_s = 0.5\n[[step]]", "duration_s = 0\n[[step]]", 1))
    out = tmp_path / "logs"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vdlm-hil: {path}: [[step]] 1 ('hold') duration_s")
    assert not out.exists()


def test_missing_file_through_the_console_script(tmp_path):
    """The installed command: exit code 2, one line on stderr, nothing in --out."""
    out = tmp_path / "logs"
    proc = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "run", str(tmp_path / "nope.toml"), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "nope.toml: cannot read" in proc.stderr
    assert not out.exists()


def test_a_bad_viewer_port_exits_2_and_creates_nothing(tmp_path, capsys):
    """It exited 2 naming --viewer-url, after the run folder was made."""
    out = tmp_path / "logs"
    assert main(["run", "--viewer", "--viewer-port", "99999", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["vdlm-hil: --viewer-port 99999: must be a port number in 1 ... 65535"]
    assert not out.exists()


DITHER = GOOD.replace('duration_s = 0.5\n[[step]]', 'duration_s = 0.5\ndither_amplitude_m = 5e-4\ndither_period_s = 0.25\n[[step]]', 1)


def test_a_dithered_hold_loads_and_plans_a_triangle(tmp_path):
    """The dither: a triangle of ±amplitude about the held l14, upwards first, at 4·amplitude/period both ways."""
    import numpy as np

    from plant.kinematics import MotorKinematics
    from plant.parameters import load_prototype
    from vdlm_hil.run.estimator import DisplacementMap
    from vdlm_hil.run.plan import plan_campaign

    path = tmp_path / "d.toml"
    path.write_text(DITHER)
    c = load_campaign(path)
    assert c.steps[0].dither_amplitude_m == 5e-4 and c.steps[0].dither_period_s == 0.25 and c.steps[1].dither_amplitude_m is None
    proto = load_prototype()
    kin = MotorKinematics(proto)
    ref = plan_campaign(c, proto, kin, DisplacementMap(kin)).references_m[0]
    held = proto.motor.l14_full_m
    speed = np.diff(ref) / c.period_s
    assert np.isclose(ref.max() - held, 5e-4, atol=1e-5) and np.isclose(held - ref.min(), 5e-4, atol=1e-5)  # sampled at 1 ms
    assert ref[1] > ref[0] == held  # from the held value, upwards first
    assert np.allclose(np.abs(speed[np.abs(np.diff(np.sign(speed), prepend=np.sign(speed[0]))) == 0]), 4 * 5e-4 / 0.25)
    assert np.isclose(ref.mean(), held, atol=2e-5)  # whole periods: as long up as down


DITHER_BAD = [
    ("dither_period_s = 0.25\n", "", "[[step]] 1 ('hold') dither_period_s: missing (a dither needs dither_amplitude_m and"),
    ("dither_amplitude_m = 5e-4\n", "dither_amplitude_m = 0.01\n", "dither_amplitude_m: must lie in (0, 0.002] m"),
    ("dither_period_s = 0.25\n", "dither_period_s = 0.005\n", "dither_period_s: must be >= 20 loop periods"),
    ("settling_time_s = 0.15\n", "settling_time_s = 0.15\ndither_amplitude_m = 1e-4\ndither_period_s = 0.2\n",
     "[[step]] 2 ('move') dither_amplitude_m: the setpoint changes in this step"),
]


CASES = [(GOOD, *b) for b in BAD] + [(DITHER, *b) for b in DITHER_BAD]


@pytest.mark.parametrize("text, old, new, message", CASES, ids=[c[3][:40] for c in CASES])
def test_bad_campaign_is_one_line(tmp_path, text, old, new, message):
    path = tmp_path / "bad.toml"
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(CampaignError) as err:
        load_campaign(path)
    text = str(err.value)
    assert text.startswith(f"{path}: ") and message in text and "\n" not in text


def test_a_dither_past_an_end_stop_is_refused_by_the_plan(tmp_path):
    """At 100 % the end stop is 2 mm away: a 2 mm dither would run into it (one line, before the run)."""
    from plant.kinematics import MotorKinematics
    from plant.parameters import load_prototype
    from vdlm_hil.run.estimator import DisplacementMap
    from vdlm_hil.run.plan import plan_campaign

    path = tmp_path / "stop.toml"
    path.write_text(DITHER.replace("dither_amplitude_m = 5e-4", "dither_amplitude_m = 0.002"))
    proto = load_prototype()
    kin = MotorKinematics(proto)
    with pytest.raises(CampaignError, match=r"\[\[step\]\] 1 \('hold'\) dither_amplitude_m: l14 121.00 ± 2 mm reaches the end stops"):
        plan_campaign(load_campaign(path), proto, kin, DisplacementMap(kin))
