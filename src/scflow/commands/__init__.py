"""One module per `scflow` sub-command (HELP, add_arguments, run), and the options several of them share."""

from __future__ import annotations


def add_threads_argument(p) -> None:
    """The --threads option of the commands that run the network (refine, demo, train); applied in their
    run() by scflow.runtime.set_threads (imported there: torch stays out of `scflow --help`)."""
    p.add_argument(
        "--threads",
        default="auto",
        metavar="N|auto",
        help="torch CPU threads (default auto: the cores other running work leaves free, or "
        "OMP_NUM_THREADS when set; a busy CPU shared by several threads runs many times slower)",
    )
