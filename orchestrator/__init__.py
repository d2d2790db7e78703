"""HILQ orchestration: configs, study stages, Ray/Tune wiring, results, report and the CLI."""
