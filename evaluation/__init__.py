"""Running manoeuvres end to end and evaluating them: in-process and over the service pair."""
