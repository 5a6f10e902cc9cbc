"""Plumbing every layer shares: configs, errors, files, checkpoints, artifacts, runs, networks."""
