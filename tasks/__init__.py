"""Prefect tasks: thin wrappers of shakecam library steps (retries, logging). No logic lives here."""
