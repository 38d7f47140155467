"""What a run leaves for people: report.html (`vdlm_hil.report.html`), its inline plots (`svg`)."""
