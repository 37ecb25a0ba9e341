"""Fault injection (issue 14): pure frame transforms (`core`), the proxy edge (`proxy`, `hil inject`) and the fault
campaign (`campaign`, `hil campaign`)."""
