"""Evaluation, a module per job:

- ``protocol``: the paper's protocol (section IV): EvalConfig, one episode, the metrics per n;
- ``runner``: its episodes in this process, a pool or on a Ray cluster, and the resume;
- ``report``: a ``policy-eval`` run's files and table;
- ``record``: the pushes of scripted policies in those episodes, as a CHID file;
- ``run_folders``: ``policy-eval`` and ``policy-train`` folders read back;
- ``tables`` and ``paper_tables``: Tables I-II, ours beside the paper's;
- ``curves``: the training curves (Figs. 9-10);
- ``results``: what ``policy-results`` writes from the tables and the curves;
- ``grasp_trials``: isolated-object grasp trials of each kind.
"""
