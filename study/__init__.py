"""The top layer: the study's orchestration (the baseline, RLHF, the whole study in
`paper`) and the paper's tables (`tables`) and report (`report`).

It alone knows where each stage's files go (`study.layout`); everything below takes
paths as arguments.
"""
