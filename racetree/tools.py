"""The debugging and authoring commands: ``view``, ``record``, ``replay``, ``nodes``, ``schema``.

Mounted by racetree.cli (:func:`add_commands`); each imports what it needs only when it runs, so
``racetree goal`` and friends start as fast as before. See docs/viewer.md.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

EXIT_OK, EXIT_FAIL, EXIT_INPUT = 0, 1, 2
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _profile(name: str):
    from racetree.diagnostics import InputError
    from racetree.profile import load_profile

    try:
        return load_profile(name)
    except InputError as exc:
        print(exc, file=sys.stderr)
        raise SystemExit(EXIT_INPUT) from None


def _until_signal() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _connect_error(what: str, endpoints: list[str], exc: Exception) -> int:
    print(f"racetree {what}: cannot reach a Zenoh router at {', '.join(endpoints)}: {exc}", file=sys.stderr)
    return EXIT_FAIL


# --- view -----------------------------------------------------------------------------------------

def cmd_view(args) -> int:
    from racetree.viewer.hub import Hub

    world = None
    if args.world:
        from racetree.scene import scene_from_world
        from skills.maps import MapError

        try:
            world = scene_from_world(args.world)
        except MapError as exc:
            print(f"racetree view: {exc}", file=sys.stderr)
            return EXIT_INPUT
    endpoints = args.connect or [DEFAULT_ENDPOINT]
    profile = _profile(args.profile)
    deadline = time.monotonic() + args.wait
    while True:
        try:
            hub = Hub(profile, endpoints, args.namespace, keep_s=args.keep, world_scene=world)
            break
        except Exception as exc:  # zenoh.ZError: no router there (yet)
            if time.monotonic() >= deadline:
                return _connect_error("view", endpoints, exc)
            print(f"racetree view: waiting for a Zenoh router at {', '.join(endpoints)} "
                  f"(up to {args.wait:g} s)", file=sys.stderr, flush=True)
            time.sleep(1.0)
    stop = _until_signal()
    try:
        if args.tty:
            from racetree.viewer.tty import run_tty

            run_tty(hub, args.service, args.every, stop)
            return EXIT_OK
        from racetree.viewer.server import ViewerServer

        try:
            server = ViewerServer(hub, args.host, args.port).start()
        except OSError as exc:
            print(f"racetree view: cannot listen on {args.host}:{args.port}: {exc.strerror or exc} "
                  "(another viewer? try --port 0 for a free one)", file=sys.stderr)
            return EXIT_FAIL
        print(f"racetree view: {server.url} (Zenoh {', '.join(endpoints)}); Ctrl-C stops", file=sys.stderr, flush=True)
        stop.wait()
        server.close()
        return EXIT_OK
    finally:
        hub.close()


# --- record / replay --------------------------------------------------------------------------------

def _channels(text: str | None) -> list[str] | None:
    return [k.strip() for k in text.split(",") if k.strip()] if text else None


def cmd_record(args) -> int:
    from racetree.recording import Recorder, RecordingError

    endpoints = args.connect or [DEFAULT_ENDPOINT]
    try:
        recorder = Recorder(args.file, _profile(args.profile), endpoints, args.namespace, _channels(args.keys),
                            json_schemas="channel" if args.jsonschema else "metadata")
    except RecordingError as exc:
        print(f"racetree record: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except Exception as exc:
        return _connect_error("record", endpoints, exc)
    stop = _until_signal()
    print(f"racetree record: recording {len(recorder.keys)} keys to {args.file}; Ctrl-C stops", file=sys.stderr,
          flush=True)
    try:
        stop.wait(args.duration)
    finally:
        counts = recorder.close()
    total = sum(counts.values())
    print(f"racetree record: {total} messages: " + ", ".join(f"{k} {n}" for k, n in sorted(counts.items()) if n),
          file=sys.stderr)
    return EXIT_OK


def cmd_replay(args) -> int:
    from racetree.recording import RecordingError, replay

    if not args.rate > 0:
        print(f"racetree replay: --rate must be > 0, got {args.rate}", file=sys.stderr)
        return EXIT_INPUT
    endpoints = args.connect or [DEFAULT_ENDPOINT]
    stop = _until_signal()
    if args.wait_for:
        print(f"racetree replay: waiting for a liveliness token on {args.wait_for}", file=sys.stderr, flush=True)
    try:
        sent = replay(args.file, endpoints, rate=args.rate, keys=_channels(args.keys), namespace=args.namespace,
                      stop=stop, listen=args.listen or None, wait_for=args.wait_for, lockstep=args.lockstep)
    except RecordingError as exc:
        print(f"racetree replay: {exc}", file=sys.stderr)
        return EXIT_INPUT
    print(f"racetree replay: {sent} messages put", file=sys.stderr)
    return EXIT_OK


# --- nodes / schema ---------------------------------------------------------------------------------

def cmd_nodes(args) -> int:
    from racetree.catalog import catalog, format_kind, markdown_leaves, update_doc

    if args.update_doc:
        changed = update_doc(args.update_doc)
        print(f"{args.update_doc}: {'updated' if changed else 'already up to date'}", file=sys.stderr)
        return EXIT_OK
    if args.markdown:
        print(markdown_leaves())
        return EXIT_OK
    kinds = catalog()
    if args.name:
        kind = kinds.get(args.name)
        if kind is None:
            import difflib

            close = difflib.get_close_matches(args.name, list(kinds), n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            print(f"racetree nodes: no node type '{args.name}'{hint}; `racetree nodes` lists them", file=sys.stderr)
            return EXIT_INPUT
        print(json.dumps(kind, indent=2) if args.json else format_kind(kind))
        return EXIT_OK
    if args.json:
        print(json.dumps(kinds, indent=2))
    else:
        for kind in kinds.values():
            print(f"{kind['name']:<20} {kind['category']:<10} {kind['doc']}")
    return EXIT_OK


def cmd_schema(args) -> int:
    from racetree.schema import tree_schema

    text = json.dumps(tree_schema(), indent=2) + "\n"
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text)
    return EXIT_OK


def add_commands(sub: argparse._SubParsersAction) -> None:
    def client(p: argparse.ArgumentParser) -> None:
        p.add_argument("--connect", action="append", metavar="EP",
                       help=f"Zenoh endpoint of a router or of the service (default {DEFAULT_ENDPOINT}); repeatable")
        p.add_argument("--namespace", metavar="NS", help="only this namespace (keys are prefixed NS/)")
        p.add_argument("--profile", default="sim", help="car profile whose key names to use (default sim)")

    p = sub.add_parser("view", help="watch running services: the live tree, map and timeline in a browser (or --tty)")
    client(p)
    p.add_argument("--port", type=int, default=8080, help="HTTP port (default 8080; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="HTTP address (default 127.0.0.1; 0.0.0.0 for the network)")
    p.add_argument("--world", metavar="FILE", help="a world file whose lights, signs and goals the map draws")
    p.add_argument("--keep", type=float, default=300.0, metavar="S", help="seconds of history to rewind (300)")
    p.add_argument("--wait", type=float, default=30.0, metavar="S", help="wait this long for the router (30 s)")
    p.add_argument("--tty", action="store_true", help="draw the tree in this terminal instead")
    p.add_argument("--service", metavar="ID", help="--tty: the service to show (NS/NAME; default the first seen)")
    p.add_argument("--every", type=float, default=0.5, metavar="S", help="--tty: redraw period (0.5 s)")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("record", help="record the Zenoh traffic to an MCAP file (ROS 2 CDR and JSON channels)")
    p.add_argument("file", metavar="FILE.mcap")
    client(p)
    p.add_argument("--keys", metavar="K,K", help="channels (scan, image, odom, pose, clock, drive, safety, "
                   "clicked_goals, goals, status, tree, events) or key expressions; default all")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this many wall seconds")
    p.add_argument("--jsonschema", action="store_true", help="give the JSON channels jsonschema schema records "
                   "(Foxglove types them; rosbags then cannot open the file). Default: schemaless JSON channels, "
                   "their schemas in the metadata record racetree.json_schemas")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="put an MCAP recording back onto Zenoh with its timing")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--connect", action="append", metavar="EP", help=f"Zenoh router endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--listen", action="append", metavar="EP", help="be the router yourself, listening here")
    p.add_argument("--namespace", metavar="NS", help="prefix every key with NS/")
    p.add_argument("--rate", type=float, default=1.0, help="speed-up (2: twice as fast; default 1)")
    p.add_argument("--keys", metavar="K,K", help="topics or channels to put; 'inputs' = what a service reads "
                   "(sensors, clock, goals), to run the recording through a tree again; default all")
    p.add_argument("--wait-for", metavar="KEY", help="wait for a liveliness token on KEY (e.g. 'racetree/alive/*') "
                   "before the first message")
    p.add_argument("--lockstep", action="store_true", help="before each clock, wait until the service has answered "
                   "(a drive command) the clock 3 clocks back, as the simulator does: tick for tick at any load")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("nodes", help="the catalogue of node types: parameters and blackboard keys")
    p.add_argument("name", nargs="?", metavar="NAME", help="one node type in full")
    p.add_argument("--json", action="store_true")
    p.add_argument("--markdown", action="store_true", help="the leaf table of docs/trees.md")
    p.add_argument("--update-doc", metavar="FILE", help="rewrite FILE's generated leaf table (docs/trees.md)")
    p.set_defaults(func=cmd_nodes)

    p = sub.add_parser("schema", help="JSON Schema of the tree file format (for editors)")
    p.add_argument("-o", "--output", metavar="FILE")
    p.set_defaults(func=cmd_schema)
