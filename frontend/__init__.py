"""Events to measurements: noise filter, event frames, propeller detection and tracking,
per-propeller RPM, and the geometry that turns detections into position and body z-axis
measurements. Imports only the data model in ``propsense`` (never ``factors``).

Public API: :class:`FrontendConfig`, :class:`Frontend` (``process(chunk) -> ChunkResult``,
``finish()``), :class:`ChunkResult`.
"""

from .config import FrontendConfig
from .frontend import ChunkResult, Frontend

__all__ = ["FrontendConfig", "Frontend", "ChunkResult"]
