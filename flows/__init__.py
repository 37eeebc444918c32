"""Prefect flows composing the tasks; the CLI and dvc.yaml stages call these."""
