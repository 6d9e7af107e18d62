"""The logged dataset store (public names in :mod:`perception.io`).

Modules, one job each: ``layout`` (format, arrays, codecs), ``frame`` (the Frame record),
``writer`` (streaming frames into a store), ``model_outputs`` (a user's model arrays to frames),
``reader`` (Dataset, open_dataset), ``location`` (local folders, and URLs to read),
``integrity`` (checks of metadata, arrays, chunks),
``replace`` (crash-safe move into place, recovery, clean-up), ``locks`` (advisory locks),
``splits`` (split_by_sequence) and ``errors``. This package imports nothing on its own, so that
:mod:`perception.atomic` can use its locks and errors cheaply.
"""
