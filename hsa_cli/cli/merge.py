"""``hsa merge A.mcap B.mcap ... -o ALL.mcap``: one recording from several.

The pieces of a resumed sweep are merged with ``hsa fit``'s rule (for a state recorded
twice a settled record beats a timed-out or bad one, among equals the later piece wins), so
``hsa fit ALL.mcap`` fits what ``hsa fit A.mcap B.mcap`` fits; recordings of one run with
different topics (a Motive take and a servo log) are interleaved by log time. The work is
``hsa_cli.recording.merge`` (docs/merge.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hsa_cli.cli.common import ForceOpt, JsonOpt, QuietOpt, console, err_console, print_json


def register(app: typer.Typer) -> None:
    @app.command("merge")
    def merge(
        recordings: Annotated[
            list[Path],
            typer.Argument(
                help="Recordings (.mcap) to merge: a resumed sweep's pieces in the order "
                "they were recorded (for a state recorded twice a settled record beats a "
                "timed-out or bad one, among equals the later wins), or recordings of one "
                "run with different topics.",
                show_default=False,
            ),
        ],
        out: Annotated[
            Path,
            typer.Option(
                "--out",
                "-o",
                help="Merged recording to write (a new file; must not be one of the inputs).",
                show_default=False,
            ),
        ],
        force: ForceOpt = False,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Merge a resumed sweep's pieces (or other recordings) into one recording file.

        Sweep pieces: the states are merged as `hsa fit` merges them (pieces in the order
        given; for a state recorded twice a settled record beats a timed-out or bad one,
        among equals the later wins; replaced states are kept on /sweep/state_replaced).
        Everything else (frames, servo state and targets) is kept and interleaved by log
        time. The same topic in two files over overlapping times is refused unless the
        files are pieces of one sweep. The metadata says the file was merged and from which
        files (name, SHA-256, data CRC).
        """
        from hsa_cli.recording.merge import merge_recordings

        command = " ".join(["hsa merge", *map(str, recordings), "-o", str(out)])
        res = merge_recordings(recordings, out, force=force, command=command)
        if json_out:
            print_json(res.as_dict())
            return
        if not quiet:
            for line in res.notices:
                err_console.print(line, highlight=False, markup=False)
        sw = res.sweep
        if sw is not None:
            what = (
                f"{sw['unique']} sweep states from {len(sw['pieces']) - len(sw['left_out'])} "
                f"piece(s) ({sw['duplicates_replaced']} re-recorded state(s) replaced: settled "
                "kept, else the later)"
            )
            if sw.get("planned") is not None:
                what += f"; {sw['unique']} of {sw['planned']} planned states" + (
                    f" ({sw['missing']} never recorded)" if sw.get("missing") else ""
                )
            console.print(what, highlight=False, markup=False)
        console.print(
            f"wrote {res.messages} messages from {len(res.inputs)} files to {res.output}",
            highlight=False,
            markup=False,
        )
