"""Offline planning: maneuvers as data (:mod:`.maneuvers`: built-ins and TOML files) and their
direct transcription into an NLP solved by IPOPT (:mod:`.planner`).  Notes: ``docs/planning.md``."""
