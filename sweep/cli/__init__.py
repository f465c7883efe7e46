"""The ``sweep`` command: thin click commands over the library.

:mod:`~sinelab.sweep.cli.app` holds the group and the console script; the commands are in
modules by verb (measure, predict, campaign, fit, report), their output formats in
:mod:`~sinelab.sweep.cli.format`, and the mapping of the library's parameter names to the
commands' flags in :mod:`~sinelab.sweep.cli.flags`.

The overwrite rules, the same for every command:

1. **Results are never replaced without ``--force``**: HDF5 data files (``run``,
   ``simulate``, ``predict``, ``campaign``, ``dropout``, ``fit --curves``) and fit results
   (``fit -o``). ``--append`` adds sweeps to an HDF5 file, ``--resume`` continues an
   interrupted ``run`` or ``campaign``.
2. **Views are regenerated**: a figure, an export (CSV, MAT, UFF, netCDF) or a report
   written to the name given with ``-o``, ``--plot`` or ``--figures`` replaces an older
   file of that name; it is made from the data, which stay.
3. **A name the command chooses never takes another run's file**: ``simulate --append``
   without ``--plot`` names its image ``OUTPUT-NAME.png`` (NAME the simulation's), not
   ``OUTPUT.png``. ``demo`` writes its own folder (``sinelab-demo/``) and replaces its own
   previous output there: it is the same built-in measurement, made again.
4. **Nothing is half-written**: every file is written under a temporary name in its folder
   and renamed when complete; a refused or failed command leaves the folder as it was.
"""
