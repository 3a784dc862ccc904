"""The seed paper's experiments and their metrics, the filter consistency study, the figures.

:mod:`~deep_speed_ins.evaluation.run` drives an evaluation: recordings
(:mod:`~deep_speed_ins.evaluation.recordings`) through the experiments
(:mod:`~deep_speed_ins.evaluation.experiments`) into a report (:mod:`~deep_speed_ins.evaluation.report`),
optionally with fold models (:mod:`~deep_speed_ins.evaluation.cross_validation`)."""
