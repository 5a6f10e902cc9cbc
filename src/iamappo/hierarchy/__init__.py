"""The hierarchy over the env: division rules, their communication, episodes under a rule, PettingZoo."""
