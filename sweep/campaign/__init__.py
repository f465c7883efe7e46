"""Measurement campaigns: one sweep config, many variants, one crash-proof HDF5 file.

Modules, each importing only those before it: :mod:`~sinelab.sweep.campaign.spec` (the
campaign file, its variants, the manifest), :mod:`~sinelab.sweep.campaign.lock` (one run
per output), :mod:`~sinelab.sweep.campaign.journal` (each sweep's journal, measuring a
variant into it), :mod:`~sinelab.sweep.campaign.output` (the HDF5 file rebuilt from the
journals, read back), :mod:`~sinelab.sweep.campaign.executors` (serial, pool, Dask behind
one interface) and :mod:`~sinelab.sweep.campaign.run` (:func:`run_campaign`, the
checkpoint loop; the crash-safety design).
"""
