"""Plumbing every layer shares: configs and errors, files, checkpoints, artifacts, runs, logs, networks."""
