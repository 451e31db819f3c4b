"""Training: Rainbow, PPO, their GDRL and population-enhanced variants (GRainbow, GPPO, PER, PEPPO),
distillation, ONNX export and shipping (torch).

- :mod:`aquashield.training.train`: ``aquashield train``, the loop, checkpoints, best-k, verification.
- :mod:`aquashield.training.rainbow`, :mod:`aquashield.training.ppo`: the learners.
- :mod:`aquashield.training.population`: the population phase (mutation, evaluation, crossover).
- :mod:`aquashield.training.distill`, :mod:`aquashield.training.teacher`: students of a trained teacher.
- :mod:`aquashield.training.export`, :mod:`aquashield.training.ensemble`: ONNX export and averaging ensembles.
- :mod:`aquashield.training.ship`: ``aquashield ship`` and ``reshield``.
- :mod:`aquashield.training.options`: the closed sets of options, importable without torch.
"""
