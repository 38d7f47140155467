"""The operator's side of a running campaign: the steps as the operator and the safe-state policy make them run, the control channel (`vdlm-hil ctl`, keys), the console lines."""
