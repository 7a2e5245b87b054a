"""Command line of the contractor reader: list an index file's recordings, download them, check a folder.

    python -m jaxadapter.contractor urls INDEX [--limit N]      print the .mp4 and .jsonl URLs (no network)
    python -m jaxadapter.contractor download INDEX --out DIR    needs network access
    python -m jaxadapter.contractor check ROOT                  read every episode; exit 1 if any is bad

Exit codes: 0 all done (for ``check``: every episode readable and paired); 1 ``check`` found an unreadable
episode or a file without its pair (the summary line is printed first); 2 an error (one ``error:`` line);
130 interrupted. A listing cut short by its reader (``| head``) ends quietly.

The reader itself is :mod:`jaxadapter.data.contractor`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .cli import run
from .data.contractor import ReaderOptions, check_folder, download, read_index


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.contractor", description=__doc__.split("\n")[0],
                                 epilog=__doc__.split("\n\n")[2].replace("``", ""), formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    u = sub.add_parser("urls", help="print the .mp4 and .jsonl URLs an index file lists (no network needed)")
    u.add_argument("index")
    u.add_argument("--limit", type=int, default=None)
    d = sub.add_parser("download", help="download what an index lists (needs network access)")
    d.add_argument("index")
    d.add_argument("--out", required=True)
    d.add_argument("--limit", type=int, default=None)
    c = sub.add_parser("check", help="find and read every episode under a folder; print counts and problems; "
                       "exit 1 if an episode is unreadable or a file has no pair")
    c.add_argument("root")
    c.add_argument("--join-segments", action="store_true")
    c.add_argument("--frame-slack", type=int, default=0)
    c.add_argument("--fractional-camera", action="store_true")
    args = ap.parse_args(argv)
    if getattr(args, "limit", None) is not None and args.limit < 0:
        ap.error(f"--limit must be >= 0, got {args.limit}")
    if getattr(args, "frame_slack", 0) < 0:
        ap.error(f"--frame-slack must be >= 0, got {args.frame_slack}")
    return run(lambda: _command(args))


def _command(args) -> int:
    if args.cmd == "urls":
        urls = read_index(args.index)[: args.limit]
        for url in urls:
            print(url)
            if url.endswith(".mp4"):
                print(url[: -len(".mp4")] + ".jsonl")
        print(
            f"# {len(urls)} recording(s). Downloading them needs network access; this command only lists "
            "them (e.g. save this output and use `wget -i` on a machine with internet).",
            file=sys.stderr,
        )
        return 0
    if args.cmd == "download":
        download(read_index(args.index)[: args.limit], args.out, log=lambda s: print(s, file=sys.stderr))
        return 0
    opts = ReaderOptions(
        join_segments=args.join_segments, frame_slack=args.frame_slack, truncate_camera=not args.fractional_camera
    )
    return check_folder(Path(args.root), opts)


if __name__ == "__main__":
    raise SystemExit(main())
