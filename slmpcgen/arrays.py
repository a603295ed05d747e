"""The numpy array types every stage passes: float64 vectors and matrices, boolean masks."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
