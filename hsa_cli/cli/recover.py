"""``hsa recover IN -o OUT``: rewrite a crashed (unfinished) recording as a finished file.

Every complete chunk up to the writer's last flush is kept (corrupt chunks are skipped and
counted); the output gets a summary, indexes and an ``hsa.recovered`` metadata record
saying what was salvaged. A finished input is copied through the same path unchanged in
content (and the command says it was not needed). An existing output is refused without
``--force``; the output is written to a temp file in the target folder and renamed into
place. A file whose records claim more than it holds (corrupt, or a decompression bomb) is
refused with one line, before anything is allocated for it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hsa_cli.cli.common import ForceOpt, JsonOpt, console, print_json
from hsa_cli.errors import InputError


def register(app: typer.Typer) -> None:
    @app.command("recover")
    def recover(
        recording: Annotated[
            Path,
            typer.Argument(
                help="Recording (.mcap) left unfinished by a crash or kill -9.", show_default=False
            ),
        ],
        out: Annotated[
            Path,
            typer.Option(
                "--out",
                "-o",
                help="Finished recording to write (must differ from the input).",
                show_default=False,
            ),
        ],
        force: ForceOpt = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Rewrite a crashed (truncated) recording as a finished file, up to its last flush."""
        from hsa_cli.files import check_new_output
        from hsa_cli.recording import read_recording, rewrite_recording

        if out.resolve() == recording.resolve():
            raise InputError(f"--out {out}: same file as the input (expected a new path)")
        label = f"--out {out}"
        check_new_output(out, force=force, label=label)  # before the (long) read
        rec = read_recording(recording)
        n = rewrite_recording(rec, out, force=force, label=label)
        r = rec.recovered
        result = {
            "input": str(recording),
            "output": str(out),
            "messages": n,
            "was_finished": r is None,
            "recovered": None
            if r is None
            else {
                "bytes_total": r.bytes_total,
                "bytes_used": r.bytes_used,
                "bytes_lost": r.bytes_lost,
                "chunks": r.chunks,
                "chunks_skipped": r.chunks_skipped,
                "last_time_s": r.last_time_s,
                "reason": r.reason,
            },
        }
        if json_out:
            print_json(result)
        elif r is None:
            console.print(f"{recording} was already finished; rewrote its {n} messages to {out}")
        else:
            console.print(f"{recording}: {r.describe()}")
            console.print(f"wrote {n} messages to {out} (finished file)")
