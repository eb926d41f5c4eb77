"""Campaigns: many recordings, one Dask task each, one table and one report (``npts-roll batch``).

:mod:`.inputs` turns the command line's inputs (bags, CSV recordings, directories, manifests) into
:class:`~.task.Recording` specs; :mod:`.task` is the pure function a worker runs for one of them;
:mod:`.campaign` submits them to a Dask cluster and collects the rows; :mod:`.table` writes
``campaign.csv`` and :mod:`.plot` ``campaign.png``.
"""
