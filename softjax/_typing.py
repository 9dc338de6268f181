"""Shape aliases (jaxtyping) used in signatures and on fields. Dimensions: n free DOFs, N nodes, E tets,
m actuators, k markers, p = 3k marker coordinates, r reduced coordinates, T1 = steps + 1 samples.
Annotations only: nothing is checked at run time."""

import numpy as np
from jaxtyping import Array, Float, Int

Vector = Float[Array, "n"]
Pressures = Float[Array, "m"]
Positions = Float[Array, "N 3"]
Gravity = Float[Array, "3"]
PressureSamples = Float[Array, "T1 m"]  # pressures (Pa) at the step times
MarkerTrajectory = Float[Array, "T1 k 3"]  # marker positions (m) at the step times

NodeArray = Float[np.ndarray, "N 3"]
DofIndex = Int[np.ndarray, "n"]
MarkerVector = Float[np.ndarray, "p"]
ReducedMatrix = Float[np.ndarray, "r r"]
ReducedInput = Float[np.ndarray, "r m"]
ReducedOutput = Float[np.ndarray, "p r"]
Basis = Float[np.ndarray, "n r"]
