"""rhinous.fusion: combines the streams into products, and owns the ``rhinous`` command line.

Today: the ``rhinous`` CLI (``info``, ``image``, ``demo``) and the figure/array
product writers. Time alignment, frame chains, filtering and the leak and debris
maps come with the fusion issue. It may import every other package; none imports it.
"""

__all__: list[str] = []
