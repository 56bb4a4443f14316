"""Running experiments: configs, the closed-loop simulator, the experiment runner, figures."""
