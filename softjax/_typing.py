"""Shape aliases (jaxtyping) used in signatures: n = free DOFs, N = nodes, E = tets, m = actuators."""

from jaxtyping import Array, Float

Vector = Float[Array, "n"]
Pressures = Float[Array, "m"]
Positions = Float[Array, "N 3"]
Gravity = Float[Array, "3"]
