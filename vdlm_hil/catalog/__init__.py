"""The catalog of runs: an SQLite index of every run folder (`store`), the `vdlm-hil runs` command (`command`)."""
