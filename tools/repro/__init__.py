"""The paper's claims at small scale (``tools/reproduce.py``, ``docs/REPRODUCTION.md``).

One module per experiment (``scale_collapse``, ``ddvo_vs_dvo``, ``table1``, ``snippets``,
``moving_object``), the equal training budget and its resumable runs (``recipe``), the shared
evaluation (``evaluate``) and the page (``page``). Every experiment writes its numbers as JSON and
its figures as PNG into ``docs/reproduction/``; the page is written from those files only.
"""
