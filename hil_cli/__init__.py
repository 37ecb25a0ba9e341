"""The `hil` command line: the top layer, above the services, the evaluation and the dashboard."""
