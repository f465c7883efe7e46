"""Identification from frequency responses: describing-function and harmonic-balance
predictions of simulated loops (:mod:`~sinelab.identify.df`, :mod:`~sinelab.identify.hb`),
measured against predicted (:mod:`~sinelab.identify.compare`), stability margins
(:mod:`~sinelab.identify.stability`), model fits (:mod:`~sinelab.identify.fit`), reports
(:mod:`~sinelab.identify.report`) and python-control interop
(:mod:`~sinelab.identify.interop`). It builds on :mod:`sinelab.instruments` and
:mod:`sinelab.data`, never on :mod:`sinelab.sweep`.
"""
