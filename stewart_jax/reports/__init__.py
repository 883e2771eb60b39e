"""Calibration and verification reports (`stewart-jax calibrate --report`): above
`calibration`.

- `content`: what the report says (JSON-able); `checks`: its fit checks' part.
- `figures`: its matplotlib figures, from the content.
- `page`: the self-contained HTML page, from the content.
- `build`: `report`, which writes them.
"""

from .build import Report as Report
from .build import report as report
