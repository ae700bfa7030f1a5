"""Progress bars: tqdm's, with one rule for output that is not a terminal.

tqdm draws nested bars (a rollout's bar inside a comparison's or a training's) on separate lines
and moves between them with cursor escape codes (``ESC [A``). A terminal obeys them; a log file or
pipe keeps them as garbage between the lines. So where the bar's stream is not a terminal, only
the outermost of the bars drawing at once draws, and the bars opened inside it are silent.
Every progress bar of optocool is this :class:`tqdm`.
"""

from __future__ import annotations

import sys

from tqdm.auto import tqdm as _tqdm


class tqdm(_tqdm):  # tqdm's own name: a drop-in replacement
    """``tqdm.auto.tqdm``; silent when nested inside another drawing bar on a non-terminal stream."""

    _drawing = 0  # bars of this class drawing now, on streams that are not terminals

    def __init__(self, *args, **kwargs):
        stream = kwargs.get("file") or sys.stderr
        try:
            tty = stream.isatty()
        except (AttributeError, ValueError):
            tty = False
        if not tty and tqdm._drawing:
            kwargs["disable"] = True
        self._counted = False
        super().__init__(*args, **kwargs)
        if not tty and not self.disable:
            tqdm._drawing += 1
            self._counted = True

    def close(self):
        if getattr(self, "_counted", False):
            tqdm._drawing -= 1
            self._counted = False
        super().close()
