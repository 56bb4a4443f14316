"""Speed benchmarks behind ``bcr bench``; each module has ``main(quick=False)``."""
