"""Report stage: report data, re-simulation, statistics, figures and rendering."""
