"""The bottom layer: what every other package may use and which uses none of them.

`common.cli` (config dataclasses from the command line, the entry-point wrapper),
`common.io` (the one atomic write, the one JSON encoder, the one clock),
`common.stats` (the paper's statistics).
"""
