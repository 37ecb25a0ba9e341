"""`hil bench jitter` and `hil bench latency` without the command line: `plan` (settings, the runs side by side,
the processes' command lines), `run` (the runner), `analysis` (each run's numbers, the report document), `wire`
(the timed bus's frame trace against the wire model), `report` (the summary table and the plots) and `workers`
(the helper processes, ``python -m rig.bench.workers ROLE``)."""
