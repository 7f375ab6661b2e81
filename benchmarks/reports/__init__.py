"""Report jobs: they run a study and write its report (tables, plots, JSON) into results/; see benchmarks/README.md."""
