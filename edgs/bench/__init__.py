"""`edgs bench`: reproduce the paper's comparisons (tables, curves, ablations) at CPU budgets.

Layout:
    suites.py         what to run: configurations, suites, budgets (quick / full)
    scenes.py         scene names -> paths and per-dataset protocol (data factor, baseline init)
    runner.py         jobs, the resumable result store, the loop that runs a suite
    trainer_runner.py the runner backed by edgs.train (init, post-processing, training, curves)
    initpost.py       init post-processing (noise on positions / colours, duplication)
    curves.py         convergence curves: reading, time to reach a target
    motion.py         per-Gaussian displacement and trajectory length over training
    tables.py         the report's numbers: formatting, tables, time to a target, sweep lines
    figures.py        the report's PNG plots
    report.py         docs/paper_results.md from the result files (sections, automatic facts)
    commands.py       the `edgs bench` sub-command
"""
