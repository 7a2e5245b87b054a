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

from .args import nonneg_int
from .cli import run, start


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.contractor", description=__doc__.split("\n")[0],
                                 epilog=__doc__.split("\n\n")[2].replace("``", ""), formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    u = sub.add_parser("urls", help="print the .mp4 and .jsonl URLs an index file lists (no network needed)")
    u.add_argument("index", help="an index file of OpenAI's (e.g. find-cave-Jul-28.json, listed in the README of "
                   "github.com/openai/Video-Pre-Training)")
    u.add_argument("--limit", type=nonneg_int, default=None, help="only the first N recordings")
    d = sub.add_parser("download", help="download what an index lists (needs network access)")
    d.add_argument("index", help="an index file, as for urls")
    d.add_argument("--out", required=True, help="folder to download into")
    d.add_argument("--limit", type=nonneg_int, default=None, help="only the first N recordings")
    c = sub.add_parser("check", help="find and read every episode under a folder; print counts and problems; "
                       "exit 1 if an episode is unreadable or a file has no pair")
    c.add_argument("root", help="folder of recordings (NAME.mp4 + NAME.jsonl, searched recursively)")
    c.add_argument("--join-segments", action="store_true", help="join a session's segments into one episode")
    c.add_argument("--frame-slack", type=nonneg_int, default=0, metavar="K",
                   help="accept up to K more frames than lines, or fewer (default 0)")
    c.add_argument("--fractional-camera", action="store_true", help="keep fractional camera degrees")
    return ap


start(__name__, lambda: parser().parse_args())  # --help and bad flags answer here, before jax is imported

from .data.contractor import ReaderOptions, check_folder, download, read_index  # noqa: E402


def main(argv=None) -> int:
    args = parser().parse_args(argv)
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
