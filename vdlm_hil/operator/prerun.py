"""Before `vdlm-hil run --backend can` drives hardware: what will run, on what, and a confirmation.

Hardware is any bus that is not a simulation: python-can's `virtual` interface, a SocketCAN
`vcan*` channel and socketcand on a loopback host (the rig node of `vdlm-hil rig`) are simulated;
everything else (a real adapter, socketcand on another host, any other interface) is taken as a
real rig, since a wrong guess that way only costs a question. For hardware the command prints the
pre-run summary (rig config, bus, each channel's calibration certificate, the limits the safety
checks and the rig's own, the campaign and its safe-state policy) and asks to go on; `--yes` skips the question
(also needed when stdin is not a terminal: no silent yes). A rig config whose certificates still
read "to enter" (rigs/prototype.toml as shipped) refuses to drive hardware unless
`--allow-uncalibrated`: its pressures and positions would be the sensors' nominal values. Nor does
a real rig start without its operator (`--operator NAME`, else the campaign's `[campaign] operator`):
every run on hardware must say who ran it.

Who ran a run (`run_operator`): `--operator`, else the campaign's; on a simulated rig, without
either, "ci" where the `CI` environment variable says it is CI (GitHub Actions, GitLab and the
project's `.ci/run` set it), else the login name; summary.json says where the name came from
(`operator_from`).
"""

from __future__ import annotations

import getpass
import ipaddress
import os
import sys

from drivers.daq import CHANNELS
from plant.errors import UserError
from vdlm_hil.text import printable

PLACEHOLDER = "to enter"


class PreRunRefused(UserError):
    """The run does not start: one line saying why (exit 2)."""


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def drives_hardware(bus: dict) -> bool:
    """Whether the effective bus settings (interface, channel, host) reach a real rig (module docstring)."""
    interface, channel = str(bus.get("interface", "")), str(bus.get("channel", ""))
    if interface == "virtual":
        return False
    if interface == "socketcan" and channel.startswith("vcan"):
        return False
    if interface == "socketcand" and _loopback(str(bus.get("host", "127.0.0.1"))):
        return False
    return True


def in_ci(env=None) -> bool:
    """Whether the `CI` environment variable says this is a CI job (set and not "", "0", "false" or "no")."""
    return (env if env is not None else os.environ).get("CI", "").strip().lower() not in ("", "0", "false", "no")


def run_operator(given: str | None, campaign, env=None) -> tuple[str | None, str]:
    """Who runs the campaign and where the name came from (module docstring): (name, source)."""
    if given:
        return given, "--operator"
    if campaign.operator:
        return campaign.operator, "the campaign's [campaign] operator"
    if in_ci(env):
        return "ci", "the CI environment variable"
    try:
        return getpass.getuser(), "the login name: no --operator, no [campaign] operator"
    except (OSError, KeyError, ImportError):  # no user name to be had (a container without one)
        return None, "not given"


def placeholder_channels(rig_config) -> list[str]:
    """Channels whose calibration certificate has not been entered."""
    return [c for c, cert in zip(CHANNELS, rig_config.calibration.certificates) if cert.lower().startswith(PLACEHOLDER)]


def _rig_limits_line(limits) -> str:
    """The rig's own limits (rig config [limits]), which the campaign's above may only tighten."""
    pressure, key = limits.max_actuator_pressure_pa
    return (f"rig limits ({limits.source}): actuator pressure <= {pressure / 1e6:g} MPa ({key}); data silent <= "
            f"{limits.max_sensor_silence_s * 1e3:g} ms; stuck <= {limits.max_frozen_s * 1e3:g} ms; margin <= "
            f"{limits.max_position_margin_m * 1e3:g} mm; overruns <= {limits.max_overrun_fraction:g} of the periods "
            f"within <= {limits.max_overrun_window_s:g} s; |safe command| <= {limits.max_safe_valve_command:g}; "
            f"Δp <= {limits.max_delta_p_pa / 1e6:g} MPa; speed <= {limits.max_speed_rpm:g} rpm")


def prerun_summary(campaign, rig_config, bus: dict, operator: str | None = None) -> str:
    """What a run on hardware will do, for the operator to read before it starts."""
    s, g, p = campaign.safety, campaign.gains, campaign.safe_state
    lines = [f"rig config: {rig_config.source}",
             "bus: " + ", ".join(f"{k} {v}" for k, v in bus.items()),
             "calibration certificates:"]
    lines += [f"  {c}: {cert or '(none given)'}" for c, cert in zip(CHANNELS, rig_config.calibration.certificates)]
    lines += [f"limits: actuator pressure <= {s.max_actuator_pressure_pa / 1e6:g} MPa (absolute); stroke within "
              f"{s.position_margin_m * 1e3:g} mm of the end stops; data stale after {s.stale_periods} periods; "
              f"{s.overrun_budget} overruns; valve command {g.u_min:g} ... {g.u_max:g}, safe {s.safe_valve_command:g}",
              _rig_limits_line(rig_config.limits),
              f"campaign: {campaign.name} ({campaign.path}), operator {operator or campaign.operator or '(not given)'}; "
              f"{len(campaign.steps)} steps, {campaign.duration_s:g} s; speeds "
              f"{', '.join(sorted({f'{st.speed_rpm:g}' for st in campaign.steps}))} rpm; Δp up to "
              f"{max(st.delta_p_pa for st in campaign.steps) / 1e6:g} MPa; displacement "
              f"{min(st.displacement for st in campaign.steps) * 100:g} ... "
              f"{max(st.displacement for st in campaign.steps) * 100:g} %",
              f"safe state: policy {p.policy}" + (f" ({p.retries} retries)" if p.policy == "retry" else "")
              + f"; pause {p.on_pause}"]
    return "\n".join(printable(line) for line in lines)  # names and paths from files: no raw control characters


def check_before_hardware(campaign, rig_config, bus: dict, *, operator: str | None, yes: bool,
                          allow_uncalibrated: bool, stdin=None, out=None) -> bool:
    """The pre-run check (module docstring); True if the bus is hardware and the run may go on,
    False if it is a simulation (nothing asked); PreRunRefused if the run must not start.
    `operator`: `--operator` (None: the campaign's, if it has one)."""
    if not drives_hardware(bus):
        return False
    stdin, out = stdin or sys.stdin, out or sys.stderr
    missing = placeholder_channels(rig_config)
    if missing and not allow_uncalibrated:
        raise PreRunRefused(f"{rig_config.source}: calibration of {', '.join(missing)}: certificate {PLACEHOLDER!r}; "
                            "enter the certificates, or run with --allow-uncalibrated")
    operator = operator or campaign.operator
    if not operator:
        raise PreRunRefused(f"a real rig needs its operator: --operator NAME, or operator = \"NAME\" in {campaign.path}'s "
                            "[campaign]; nothing was run")
    print("vdlm-hil: about to drive a real rig:\n" + prerun_summary(campaign, rig_config, bus, operator), file=out)
    if missing:
        print(f"WARNING: {len(missing)} channel(s) run on nominal, uncalibrated values (--allow-uncalibrated)", file=out)
    if yes:
        return True
    if not stdin.isatty():
        raise PreRunRefused("driving a real rig needs a confirmation: run from a terminal, or pass --yes")
    print("Start the campaign on this rig? [y/N] ", end="", file=out, flush=True)
    answer = stdin.readline().strip().lower()
    if answer not in ("y", "yes"):
        raise PreRunRefused("not confirmed; nothing was run")
    return True
