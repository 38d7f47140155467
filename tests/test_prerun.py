"""Before `--backend can` drives a real rig: simulated buses are let through without a question; a
real one gets the pre-run summary and needs a yes; rigs/prototype.toml's placeholder certificates
refuse unless --allow-uncalibrated. The refusals happen before any bus is opened (exit 2)."""

import io
import subprocess
import sys

import pytest

from drivers.calibration import RIGS_DIR, SIM_RIG, load_rig_config
from vdlm_hil.operator.prerun import PreRunRefused, check_before_hardware, drives_hardware, run_operator
from vdlm_hil.run.campaign import DEFAULT_CAMPAIGN, load_campaign


@pytest.mark.parametrize("bus, hardware", [
    ({"interface": "virtual", "channel": "x"}, False),
    ({"interface": "socketcan", "channel": "vcan0"}, False),
    ({"interface": "socketcand", "channel": "can0", "host": "127.0.0.1"}, False),
    ({"interface": "socketcand", "channel": "can0", "host": "localhost"}, False),
    ({"interface": "socketcan", "channel": "can0"}, True),
    ({"interface": "socketcand", "channel": "can0", "host": "192.168.1.20"}, True),
    ({"interface": "pcan", "channel": "PCAN_USBBUS1"}, True),
])
def test_what_counts_as_hardware(bus, hardware):
    assert drives_hardware(bus) is hardware


class Tty(io.StringIO):
    def isatty(self):
        return True


def test_real_rig_asks_and_refuses_placeholders():
    campaign = load_campaign(DEFAULT_CAMPAIGN)
    proto = load_rig_config(RIGS_DIR / "prototype.toml")
    bus = {**proto.bus}
    with pytest.raises(PreRunRefused, match="to enter.*--allow-uncalibrated"):
        check_before_hardware(campaign, proto, bus, operator="ann", yes=True, allow_uncalibrated=False)
    out = io.StringIO()
    assert check_before_hardware(campaign, proto, bus, operator="ann", yes=False, allow_uncalibrated=True, stdin=Tty("y\n"), out=out)
    text = out.getvalue()
    for needed in ("prototype.toml", "socketcan", "can0", "actuator1_cap_pa: to enter", "16 MPa", "campaign: default",
                   "operator ann",
                   "policy continue", "[y/N]", "uncalibrated"):
        assert needed in text, needed
    with pytest.raises(PreRunRefused, match="not confirmed"):
        check_before_hardware(campaign, proto, bus, operator="ann", yes=False, allow_uncalibrated=True, stdin=Tty("\n"), out=out)
    with pytest.raises(PreRunRefused, match="--yes"):  # no terminal, no silent yes
        check_before_hardware(campaign, proto, bus, operator="ann", yes=False, allow_uncalibrated=True, stdin=io.StringIO(""), out=out)
    sim = load_rig_config(SIM_RIG)
    assert not check_before_hardware(campaign, sim, {**sim.bus}, operator=None, yes=False, allow_uncalibrated=False)


def test_command_refuses_before_anything_runs(tmp_path):
    out = tmp_path / "logs"
    proc = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "run", "--backend", "can", "--rig-config",
                           str(RIGS_DIR / "prototype.toml"), "--out", str(out)], capture_output=True, text=True,
                          timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 2 and not out.exists()
    assert proc.stderr.strip().splitlines()[-1].startswith("vdlm-hil: ") and "to enter" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_real_rig_needs_its_operator():
    """Neither --operator nor the campaign's: refused before the summary is printed or anything
    asked; the campaign's operator is enough."""
    import dataclasses

    campaign = load_campaign(DEFAULT_CAMPAIGN)
    assert not campaign.operator  # the shipped default names nobody
    proto = load_rig_config(RIGS_DIR / "prototype.toml")
    out = io.StringIO()
    with pytest.raises(PreRunRefused, match=r"a real rig needs its operator: --operator NAME, or operator"):
        check_before_hardware(campaign, proto, {**proto.bus}, operator=None, yes=True, allow_uncalibrated=True, out=out)
    assert out.getvalue() == ""
    named = dataclasses.replace(campaign, operator="c. lee")
    assert check_before_hardware(named, proto, {**proto.bus}, operator=None, yes=True, allow_uncalibrated=True, out=out)
    assert "operator c. lee" in out.getvalue()


def test_who_ran_a_run():
    """--operator, else the campaign's, else "ci" only where the CI variable says so, else the login."""
    import dataclasses
    import getpass

    campaign = load_campaign(DEFAULT_CAMPAIGN)
    named = dataclasses.replace(campaign, operator="c. lee")
    assert run_operator("ann", named, {"CI": "true"}) == ("ann", "--operator")
    assert run_operator(None, named, {"CI": "true"})[0] == "c. lee"
    assert run_operator(None, campaign, {"CI": "true"}) == ("ci", "the CI environment variable")
    for env in ({}, {"CI": ""}, {"CI": "false"}, {"CI": "0"}):
        assert run_operator(None, campaign, env)[0] == getpass.getuser(), env


def test_command_without_an_operator_refuses_a_real_rig(tmp_path):
    out = tmp_path / "logs"
    proc = subprocess.run([sys.executable, "-m", "vdlm_hil.cli", "run", "--backend", "can", "--rig-config",
                           str(RIGS_DIR / "prototype.toml"), "--allow-uncalibrated", "--yes", "--out", str(out)],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 2 and not out.exists() and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("vdlm-hil: a real rig needs its operator")
