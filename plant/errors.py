"""The root of the errors that are the user's to fix, for every layer (plant, drivers, vdlm_hil).

`UserError`: something the user got wrong or must set right — a file (parameters, campaign, rig
config, run log, CSV), an option, a folder that cannot take the output, a rig that cannot be reached.
Its message is one line naming the file, key, option or bus and what is wrong; `vdlm-hil` prints it
and exits with code 2. Every other exception is a bug in the software and is reported as one
(vdlm_hil.cli). It lives here, in the lowest layer, because `plant` may import neither `drivers`
nor `vdlm_hil`; `vdlm_hil.errors` re-exports it with the subclasses of each area.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """Input the user must correct (file, option, output folder, unreachable rig): one line."""


class OptionError(UserError, ValueError):
    """A command-line option or an API argument chosen by the user that cannot be used."""


class OutputFolderError(UserError, OSError):
    """An output folder that cannot be made or written: one line naming it and what the OS said."""


def output_folder(path: str | Path, what: str = "output folder", error: type[UserError] = OutputFolderError) -> Path:
    """`path` made (with its parents), checked writable and returned, or `error` naming it ("<what>
    <path>: not writable: <the OS's reason>"): a folder that cannot take the files stops a command
    before any work."""
    import tempfile

    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-check-"):
            pass
    except OSError as exc:
        raise error(f"{what} {out}: not writable: {exc.strerror or exc}") from None
    return out
