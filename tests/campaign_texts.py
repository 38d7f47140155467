"""Campaign files the tests write, built from one header and one step form (the format of
`vdlm_hil.run.campaign`), so that each test names only what it changes. The texts may keep
`str.format` fields ("{hold}") for the test to fill."""

GAINS = "[controller]\nkp_per_m = 50.50\nki_per_m_s = 1481.6\n"
"""campaigns/default.toml's PI gains."""
HOLD_100 = 0.01
"""The shipped campaigns' hold band at 100 % (±1 %): the geometry's map is 3.4 % per mm of l14 there,
so the Hall sensor's own noise reaches ±0.22 % in a second; the paper's ±0.2 % was its geometry's."""


def step(name: str = "hold", duration_s: float = 0.3, displacement: float = 1.0, *,
         settling_time_s: float | None = None, criteria: str = "") -> str:
    """One `[[step]]` at 40 rpm and 5 MPa; `criteria` the lines of its `[step.criteria]`."""
    text = f'[[step]]\nname = "{name}"\nspeed_rpm = 40.0\ndelta_p_pa = 5e6\ndisplacement = {displacement}\n'
    if settling_time_s is not None:
        text += f"settling_time_s = {settling_time_s}\n"
    text += f"duration_s = {duration_s}\n"
    return text + (f"[step.criteria]\n{criteria}" if criteria else "")


def campaign(name: str, *steps: str, header: str = "", tables: str = "") -> str:
    """A campaign file: `[campaign]` with its name and `header` lines, the gains, `tables` (a
    `[safety]` table, alarms), then the steps."""
    return f'[campaign]\nname = "{name}"\n{header}{GAINS}{tables}' + "".join(steps)


def can_steps(settle_within_s: float | None = None) -> tuple[str, str]:
    """The cross-process tests' steps: hold 100 % for 1.5 s (within HOLD_100 after 0.5 s), then Eq 7 to 50 %."""
    return (step("hold 100 %", 1.5, criteria=f"hold_after_s = 0.5\nhold_within = {HOLD_100}\n"),
            step("100 -> 50 %", 1.0, 0.5, settling_time_s=0.15,
                 criteria="" if settle_within_s is None else f"settle_within_s = {settle_within_s}\n"))
