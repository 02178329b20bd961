"""The command lines of the labelling server and its ``gold`` and ``export`` commands."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    """Command line of the server (``--field=value``, parsed by :mod:`common.cli`)."""

    dataset: str = ""
    host: str = "127.0.0.1"
    port: int = 8765
    mode: str = "pairs"
    # Where people's labels/ and ratings/ go; empty: <dataset>/people (never the
    # simulated raters' <dataset>/labels, so the two never mix by default).
    store: str = ""
    verbose: bool = False
    # Remote labellers (docs/LABELLING.md, "A remote crowd"): the address people open,
    # whose host name the Host and Origin checks accept; a certificate to serve HTTPS.
    public_url: str = ""
    tls_cert: str = ""
    tls_key: str = ""


@dataclasses.dataclass(frozen=True)
class GoldConfig:
    """Command line of ``gold``: an expert's clear answers become the gold pairs."""

    dataset: str = ""
    from_labels: str = ""


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """Command line of ``export``: merge every person's files into one label file."""

    dataset: str = ""
    out: str = ""
    ratings_out: str = ""
    store: str = ""
    all_answers: bool = False  # keep superseded answers too (default: latest per item)
    # Quality control (train/labelling/quality.py): labellers who fail the gold items are
    # left out of the export; the per-labeller report goes beside the output.
    drop_careless: bool = True
    min_gold: int = 3  # gold items a labeller must have answered before the rule applies
    min_agreement: float = 0.75  # ... and the share of them they must get right
