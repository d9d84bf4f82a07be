"""The presets: one TOML file per task family, the settings docs/results.md measured as best for each env id
(read by hp_common/settings.py; docs/presets.md says how they resolve)."""
