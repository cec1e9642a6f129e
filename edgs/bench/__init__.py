"""`edgs bench`: reproduce the paper's comparisons (tables, curves, ablations) at CPU budgets.

Layout:
    suites.py   what to run: configurations, suites, budgets (quick / full)
    scenes.py   scene names -> paths and per-dataset protocol (data factor, baseline init)
    runner.py   jobs, the resumable result store, the trainer-backed runner
    initpost.py init post-processing (noise on positions / colours, duplication)
    curves.py   convergence curves: reading, time to reach a target
    motion.py   per-Gaussian displacement and trajectory length over training
    report.py   docs/paper_results.md + PNG plots from the result files
    commands.py the `edgs bench` sub-command
"""
