"""Progress bars that stay readable in logs.

On a terminal a bar redraws in place; written to a file or a container log every redraw is a new
chunk of text, so there the bar updates at most every `LOG_INTERVAL_S` seconds, each on its own
line.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

LOG_INTERVAL_S = 30.0


def progress_bar(iterable=None, **kwargs) -> tqdm:
    """`tqdm(iterable, **kwargs)` with log-friendly settings when stderr is not a terminal."""
    if not sys.stderr.isatty():
        kwargs.update(mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S, ncols=100,
                      dynamic_ncols=False, ascii=True)
        kwargs.setdefault("bar_format", "{desc}: {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}\n")
    return tqdm(iterable, **kwargs)
