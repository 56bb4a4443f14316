"""Reading finished runs back (runs.csv, load_runs), scoring them against baselines, and the
bootstrap intervals of the run summaries."""
