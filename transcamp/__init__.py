"""TransCamP: graph-transformer 6-DoF camera relocalization.

Each pipeline stage is a module named after it (docs/architecture.md lists them all): ``datasets``
(readers), ``graph`` (features, matches, the view graph and its cache), ``model`` (the network),
``loss``, ``training``, ``localizer`` (the one prediction sequence behind ``eval``, ``localize``
and ``serve``), ``refine`` (geometric refinement), ``evaluate``, ``mapping`` (``transcamp map``),
``view`` (the 3D page), ``score`` and ``formats`` (peer poses files), ``bench``.
"""

__version__ = "0.3.0"
