"""Annotating a session: the rules shared by ``workbench annotate``'s batch runs and its labelling page.

:mod:`workbench.annotating.core` holds what makes a frame's mask (the
proposal's seeds, the previous frame, the strokes) and how it is written to
the store; :mod:`workbench.annotating.labelling` keeps a page's frames
(cached, computed ahead); :mod:`workbench.annotating.server` serves the page.
"""
