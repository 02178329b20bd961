"""The commands: serve (:func:`make_server`, :func:`serve`), ``export``, ``gold``,
``invite`` and ``revoke`` (:func:`main`)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from common import net
from common.cli import ConfigError, parse_config
from train import labels as L
from train.dataset import DatasetError
from train.labelling import quality as Q
from train.labelling.app import LABELLER_RE, LABELLER_RULE, MODES, LabelApp
from train.labelling.config import ExportConfig, GoldConfig, ServerConfig
from train.labelling.dataset import load_label_dataset
from train.labelling.export import ExportError, export_labels
from train.labelling.http import LabelHTTPServer
from train.labelling.invites import InviteBook, InviteConfig, invite_link
from train.labelling.store import PEOPLE_DIR, LabelStore


def _labeller_id_or_config_error(value: str) -> None:
    if not LABELLER_RE.fullmatch(value):
        raise ConfigError(f"--labeller must be {LABELLER_RULE}; got {value!r}")


def make_server(config: ServerConfig) -> LabelHTTPServer:
    """Load the dataset, check the store and bind the socket (not yet serving)."""
    if not config.dataset:
        raise ConfigError("--dataset=datasets/NAME is required")
    if config.mode not in MODES:
        raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {config.mode!r}")
    ds = load_label_dataset(config.dataset, config.mode)
    store = LabelStore(config.store or ds.root / PEOPLE_DIR)
    app = LabelApp(ds, store, config.mode, config.verbose)
    if not net.is_loopback(config.host):
        # Reachable by others: only invited people, under the name they were given.
        if not app.invites.labellers():
            raise ConfigError(
                f"refusing to listen on {config.host} without invites: anyone who reaches "
                "it could read and overwrite answers. Create them with `python -m "
                f"train.labelling invite --store={store.root} --labeller=ID`, or bind "
                "--host=127.0.0.1")
        if not config.public_url:
            raise ConfigError("--public_url=https://NAME/ is needed with a network --host: "
                              "the address labellers open (its host is the only Host "
                              "name the server accepts)")
        if not (config.tls_cert or config.public_url.startswith("https://")):
            app.log("warning: plain HTTP on a network address: invite cookies and answers "
                    "cross the network unencrypted; give --tls_cert/--tls_key or serve "
                    "behind an HTTPS reverse proxy (docs/LABELLING.md)")
    if bool(config.tls_cert) != bool(config.tls_key):
        raise ConfigError("--tls_cert and --tls_key go together")
    store.prepare(app.log)
    try:
        server = LabelHTTPServer((config.host, config.port), app, config.public_url)
    except OSError as e:
        raise ConfigError(f"cannot listen on {config.host}:{config.port}: {e.strerror}; "
                          f"pick another --port") from None
    if config.tls_cert:
        import ssl

        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        try:
            ctx.load_cert_chain(config.tls_cert, config.tls_key)
        except (OSError, ssl.SSLError) as e:
            server.server_close()
            raise ConfigError(f"cannot load --tls_cert/--tls_key: {e}") from None
        server.socket = ctx.wrap_socket(server.socket, server_side=True)
        server.tls = True
    return server


def serve(config: ServerConfig) -> None:
    """Run the server until Ctrl-C. Nothing to flush on exit: every answer is on disk."""
    server = make_server(config)
    app = server.app
    n = len(app.dataset.pairs) if app.mode == "pairs" else len(app.dataset.traj_ids)
    what = "pairs" if app.mode == "pairs" else "videos to rate"
    folder = "labels" if app.mode == "pairs" else "ratings"
    print(f"label_server: {app.dataset.name}: {n} {what}; answers go to "
          f"{app.store.root / folder}/human_<labeller>.jsonl", flush=True)
    print(f"label_server: open {server.url}  (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``[serve] --dataset=...`` or ``export --dataset=... --out=...``."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        if args and args[0] == "export":
            econf, _ = parse_config(args[1:], {"default": ExportConfig}, "default")
            counts = export_labels(econf)
            parts = []
            if "preferences" in counts:
                parts.append(f"{counts['preferences']} preferences from "
                             f"{counts['preference_labellers']} labeller(s) -> {econf.out}")
            if "ratings" in counts:
                parts.append(f"{counts['ratings']} ratings from {counts['rating_labellers']} "
                             f"labeller(s) -> {econf.ratings_out}")
            print("label_server export: " + "; ".join(parts))
            for who, why in counts["dropped"].items():
                print(f"label_server export: left out {who}: {why}")
            print(f"label_server export: per-labeller agreement -> {counts['quality']}")
            return 0
        if args and args[0] == "gold":
            gconf, _ = parse_config(args[1:], {"default": GoldConfig}, "default")
            if not gconf.dataset or not gconf.from_labels:
                raise ConfigError("gold needs --dataset=DIR and --from_labels=FILE (an "
                                  "expert's answers)")
            ds = load_label_dataset(gconf.dataset, mode=None)
            gold = Q.gold_from_labels(L.read_labels(gconf.from_labels))
            unknown = sorted(p for p in gold if ds.pair(p) is None)
            if unknown:
                raise ConfigError(f"{gconf.from_labels}: pairs not in {ds.root}: "
                                  f"{', '.join(unknown[:5])}")
            path = Q.write_gold(ds.root, gold, Q.load_gold(ds.root)["ratings"])
            print(f"label_server: {len(gold)} gold pairs -> {path}")
            return 0
        if args and args[0] in ("invite", "revoke"):
            iconf, _ = parse_config(args[1:], {"default": InviteConfig}, "default")
            if not iconf.store or not iconf.labeller:
                raise ConfigError(f"{args[0]} needs --store=DIR and --labeller=ID")
            _labeller_id_or_config_error(iconf.labeller)
            book = InviteBook(iconf.store)
            if args[0] == "revoke":
                book.revoke(iconf.labeller)
                print(f"label_server: revoked {iconf.labeller}'s invite in {book.path}")
                return 0
            token = book.create(iconf.labeller, admin=iconf.admin)
            print(f"label_server: invite for {iconf.labeller}"
                  f"{' (admin)' if iconf.admin else ''}: {invite_link(iconf.url, token)}")
            print(f"label_server: only its hash is kept, in {book.path}; send the link to "
                  "that person alone")
            return 0
        if args and args[0] == "serve":
            args = args[1:]
        sconf, _ = parse_config(args, {"default": ServerConfig}, "default")
        serve(sconf)
        return 0
    except (ConfigError, DatasetError, ExportError, L.LabelFormatError) as e:
        print(f"label_server: {e}", file=sys.stderr)
        return 2
