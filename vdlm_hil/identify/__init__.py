"""Bringing the model to a rig: identify the parameters a rig decides from its own runs.

    targets.py    what a run recorded, reduced to targets with their 1σ (holds with a dither, moves)
    model.py      the cheap, batched model evaluations the targets need (a hold's periodic cycle, a move)
    free.py       the parameters the fit may move, their ranges; the rig's sensor terms beside them
    fit.py        bounded least squares on the sweep's executor; what the data can tell apart
    paramfile.py  the parameter file rewritten with the identified values, its comments kept
    report.py     the report: Markdown, JSON, a figure
    design.py     the identification campaign, derived from the model (`python -m vdlm_hil.identify.design`)
    command.py    `vdlm-hil identify`
"""
