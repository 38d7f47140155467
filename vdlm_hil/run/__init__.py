"""The run of a campaign: campaign files, the fixed-rate loop, estimator, controller, safety, the sample ring, the runner."""
