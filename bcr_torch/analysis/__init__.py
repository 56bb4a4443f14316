"""Reading finished runs back (runs.csv, load_runs) and scoring them against baselines."""
