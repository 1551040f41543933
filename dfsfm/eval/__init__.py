"""Evaluation: pose metrics (`poses`), point-cloud metrics (`triangulation`), benchmark readers
(`datasets`), the runner `benchmark.evaluate(cfg)` behind `eval.py`, and tables / plots (`report`)."""
