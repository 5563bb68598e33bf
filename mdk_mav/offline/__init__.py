"""The offline path: a recorded flight through the twin, shared by ``mdk-mav replay`` and the benches.

    runner.py   log + model -> StateSeries on the model grid -> evolving / frozen TwinRun, per sample
    summary.py  TwinRuns -> the summary.json dict (RMSE against baselines, counters, why C is undefined)
    outputs.py  the replay's files: output-dir guard, annotated stream, credibility.csv, report.png, summary
    realtime.py pacing and streaming the annotated stream to a GCS (``replay --realtime``), Ctrl-C handling
"""
