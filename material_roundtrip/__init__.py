"""The round trip: ground truth → simulated capture → fit → re-render, against the analytic
baselines fitted to the same capture, with held-out lights, novel views and an HTML
report (``docs/roundtrip.md``)."""
