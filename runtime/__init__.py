"""The runtime: scheduler and clocks, tracking pipeline, configuration, CLI."""
