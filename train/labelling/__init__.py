"""A local web page where people label preference pairs and rate humanness.

    python -m train.labelling --dataset=datasets/NAME [--host=127.0.0.1] [--port=8765]
        [--mode=pairs|ratings] [--store=DIR] [--verbose=true]
    python -m train.labelling export --dataset=datasets/NAME --out=FILE.jsonl
        [--ratings_out=FILE.jsonl] [--store=DIR] [--all_answers=true] [--drop_careless=..]
    python -m train.labelling invite|revoke --store=DIR --labeller=ID   (invites.py)
    python -m train.labelling gold --dataset=datasets/NAME --from_labels=FILE   (quality.py)

docs/LABELLING.md is the user's side; this docstring is the why of the design.

- **Standard library HTTP** (``http.server.ThreadingHTTPServer``): the server has five
  routes, one user per browser tab and runs on 127.0.0.1, so a framework would add a
  dependency (and an ASGI runner) without removing any code that matters here. The one
  part the standard library lacks, byte ranges for ``<video>`` seeking and looping, is
  :func:`parse_range` plus a streaming loop.
- **Storage**: one append-only JSON-lines file per labeller,
  ``<store>/labels/human_<id>.jsonl`` (``ratings/`` for ratings; the store defaults to
  ``<dataset>/people``, apart from the simulated raters' ``<dataset>/labels``), written with
  :func:`train.labels.append_records` (``flock`` + ``fsync``) *before* the answer is
  acknowledged. That is the simulated raters' format, so a reward model reads people,
  raters or both with ``train.labels.read_labels`` and export is only a merge. Per-labeller
  files mean two labellers never write the same file; the lock per labeller serialises two
  tabs of the same person. A crash can at worst leave one unacknowledged, incomplete last
  line, which :func:`repair_torn_tail` moves aside at start-up.
- **Resume needs no state** beyond those files: the next item is the first in dataset
  order that the labeller has not answered, and left/right come from a hash of labeller
  and pair (:func:`sides`), so reloads and restarts show the same sides.
- **No global state**: the dataset, store and mode live on :class:`LabelApp`, which a
  request handler reaches through its server; tests run several servers in one process.

The modules, in import order (each imports only earlier ones, ``invites`` and
``quality``): ``config`` (the command lines), ``dataset`` (the dataset view,
:func:`sides`), ``store`` (the label files), ``app`` (:class:`LabelApp`), ``http``
(:func:`parse_range`, the server and its request handler), ``export``, ``cli``
(:func:`make_server`, :func:`serve`, :func:`main`). This package re-exports their
public names.
"""

from common.cli import ConfigError
from train.dataset import DatasetError, Pair
from train.labelling.app import LABELLER_RE, LABELLER_RULE, MODES, HTTPError, LabelApp
from train.labelling.cli import main, make_server, serve
from train.labelling.config import ExportConfig, GoldConfig, ServerConfig
from train.labelling.dataset import LabelDataset, load_label_dataset, sides
from train.labelling.export import ExportError, export_labels
from train.labelling.http import (
    MAX_BODY_BYTES,
    LabelHTTPServer,
    LabelRequestHandler,
    RangeNotSatisfiable,
    parse_range,
)
from train.labelling.store import LabelStore, repair_torn_tail

__all__ = [
    # config
    "ServerConfig", "GoldConfig", "ExportConfig",
    # dataset
    "LabelDataset", "load_label_dataset", "sides",
    # store
    "repair_torn_tail", "LabelStore",
    # app
    "MODES", "LABELLER_RE", "LABELLER_RULE", "HTTPError", "LabelApp",
    # http
    "MAX_BODY_BYTES", "RangeNotSatisfiable", "parse_range", "LabelHTTPServer",
    "LabelRequestHandler",
    # export and cli
    "ExportError", "export_labels", "make_server", "serve", "main",
    # the errors and pairs these raise and return
    "ConfigError", "DatasetError", "Pair",
]
