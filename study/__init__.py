"""The top layer: the study's orchestration (the baseline, RLHF, the paper's report).

It alone knows where each stage's files go (`study.layout`); everything below takes
paths as arguments.
"""
