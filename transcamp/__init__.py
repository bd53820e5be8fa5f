"""TransCamP: graph-transformer 6-DoF camera relocalization.

Stages, one module each: ``poses`` (geometry), ``posefile`` (poses files), ``metrics``,
``datasets`` (readers), ``synth`` (synthetic scene), ``windows`` (frames -> graph windows),
``features``/``matching``/``viewgraph`` (view graph construction), ``prepare`` (cache),
``model`` (network), ``loss``, ``train``, ``evaluate``, ``localize``, ``demo``, ``bench``.
"""

__version__ = "0.2.0"
