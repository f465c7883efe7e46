"""The live view: the FRF growing point by point in a browser while a sweep runs
(``sweep run --live``, ``sweep campaign --live``), and the same page for finished files
(``sweep view``).

* :mod:`~sinelab.sweep.live.feed`: :class:`LiveFeed`, the thread-safe record of what is
  measured (an observer of the run, :mod:`sinelab.sweep.observe`), and
  :func:`feed_from_files`;
* :mod:`~sinelab.sweep.live.server`: :class:`LiveServer`, the local web server
  (:mod:`http.server`, a daemon thread) of the page and the feed's JSON;
* ``static/``: the page (``index.html``, ``live.js``, ``live.css``) and Plotly.js.

The page shows, per response, a Bode magnitude (dB) and phase (deg) plot on a log
frequency axis with the band of two standard uncertainties (of one component of ``R``,
as the report's figures); unsettled points and points in excess scatter hollow, points
during which an instrument flag fired as crosses; the progress ``k/n points`` with the
ETA; every sweep of a campaign and which is running. A cursor readout gives f, |R| (dB),
arg R (deg), u and the flags of the point under the mouse. Curves are switched on and off
in the legend; predictions ``NAME-pred``, ``NAME-fit``, ``NAME-hb`` are drawn in their
measurement's colour, dashed (dash-dot, dotted); an open loop (``OL``, ``-o/u``) has a
Nyquist view.

Why Plotly.js. An analyser's display needs zoom and pan, a cursor readout, curves
toggled from the legend, log axes, and redraws several times a second as points
arrive. Plotly.js has all of them built in (SVG plots, hover events with the point's
data, ``Plotly.react`` that redraws only what changed and keeps the user's zoom through
``uirevision``), is maintained by Plotly with regular releases, and is MIT-licensed: a
hand-written canvas plot would have to redo each of these and be tested for each. The
price is its size (4.8 MB, loaded once from this machine). It ships here pinned:
**plotly.js v4.1.1** (``static/plotly.min.js``, unmodified from the plotly 7.2.0
Python wheel; sha256 ``3b6e15d4...668d721f``), with its licence
(``static/LICENSE-plotly.txt``). The page loads nothing from the network.
"""

from sinelab.sweep.live.feed import LiveFeed, feed_from_files
from sinelab.sweep.live.server import LiveServer

__all__ = ["PLOTLY_JS_VERSION", "LiveFeed", "LiveServer", "feed_from_files"]

#: the version of the Plotly.js shipped in ``static/plotly.min.js``
PLOTLY_JS_VERSION = "4.1.1"
