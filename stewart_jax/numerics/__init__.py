"""Numerics, the bottom layer: what any model could use, nothing of a Stewart platform.

- `lm`: the vectorised Levenberg-Marquardt core (robust losses by IRLS, min-norm steps).
- `linalg`: small dense linear algebra written as loops (Cholesky, Jacobi eigh).
- `batching`: single-instance functions over leading batch dimensions.
- `cache`: JAX's persistent compilation cache, and the compiler options of one-shot programs.
"""

from .cache import use_compilation_cache as use_compilation_cache
from .lm import LMResult as LMResult
from .lm import levenberg_marquardt as levenberg_marquardt
