"""The user's errors (`UserError`, defined in `plant.errors` so that every layer can raise it) and
where each area's subclass lives. `vdlm-hil` turns exactly these into one line and exit code 2;
any other exception is a bug (exit code 4, vdlm_hil.cli).

    plant.errors.OptionError              a command-line option or argument that cannot be used
    plant.errors.OutputFolderError        an output folder that cannot be made or written
    plant.parameters.ParameterError       a parameter file or rig config (drivers.calibration)
    drivers.daq.DaqError                  a bus, rig or trace that cannot be opened or reached
    drivers.faults.FaultError             a fault spec
    vdlm_hil.run.campaign.CampaignError   a campaign file
    vdlm_hil.run.runner.LogFolderError    a log folder without write access or room
    vdlm_hil.recording.mcap_log.RunLogError   a run log that cannot be read or recovered
    vdlm_hil.compare.records.CompareError     input that cannot be compared (CSV, columns, --tol)
    vdlm_hil.identify.targets.IdentifyError   input identify cannot use (a run without dithered holds, --free, --out)
"""

from plant.errors import OptionError, OutputFolderError, UserError, output_folder

__all__ = ["OptionError", "OutputFolderError", "UserError", "output_folder"]
