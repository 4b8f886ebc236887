"""Mutants of the outer box maps' curvature bound (vibrojax/boxes.py, ``Outer``) and of the
boxes the outer maps enclose (vibrojax/setoriented.py, ``_outer_rects``); see README.md."""

B = "vibrojax/boxes.py"
S = "vibrojax/setoriented.py"
T = "tests/test_boxmaps.py::"
HAND = T + "test_interpolation_error_is_the_multilinear_bound_by_hand"
VERTEX = T + "test_curvature_padding_is_tight_at_a_vertex_and_holds_the_exact_image"

MUTANTS = [
    {"name": "outer-curvature-half-width",
     "breaks": "curvature padding with half the lattice cell width (a quarter of the bound)",
     "file": B, "old": "h = width / (self.k - 1)", "new": "h = width / (2 * (self.k - 1))",
     "tests": (HAND, VERTEX + "[20]")},
    {"name": "outer-curvature-double-width",
     "breaks": "curvature padding with twice the lattice cell width (4x too wide)",
     "file": B, "old": "h = width / (self.k - 1)", "new": "h = 2 * width / (self.k - 1)",
     "tests": (HAND, VERTEX + "[20]")},
    {"name": "outer-curvature-box-width",
     "breaks": "curvature padding with the box width, not the lattice cell width (k > 2)",
     "file": B, "old": "h = width / (self.k - 1)", "new": "h = width",
     "tests": (HAND,)},
    {"name": "outer-curvature-transposed",
     "breaks": "curvature bound sum_j M_ji h_j^2 / 8 (M transposed)",
     "file": B, "old": "return M @ (h**2) / 8.0", "new": "return M.T @ (h**2) / 8.0",
     "tests": (HAND, VERTEX + "[20]")},
    {"name": "outer-curvature-wrong-depth",
     "breaks": "the engine pads by the curvature bound of the next depth's boxes",
     "file": S,
     "old": "self.grid.width(d) + 4 * (self.points.k - 1) * _box_slack(self.grid)))",
     "new": "self.grid.width(d + 1) + 4 * (self.points.k - 1) * _box_slack(self.grid)))",
     "tests": (VERTEX + "[20]", VERTEX + "[21]")},
    {"name": "outer-interval-box-inward",
     "breaks": "the interval enclosure is taken over centre -+ radius as rounded, inward "
               "about half the time (part of the exact image lost for a steep map)",
     "file": S,
     "old": "blo = _place(grid, keys, shifts, cells, width, -u)[:, 0] - eps_box",
     "new": "blo = _place(grid, keys, shifts, cells, width, -u)[:, 0]",
     "tests": (T + "test_rigorous_outer_maps_enclose_the_exact_box_of_a_steep_map[mode0]",)},
    {"name": "outer-lattice-inward",
     "breaks": "the corner lattice is placed as rounded, inward about half the time",
     "file": S,
     "old": "x = x0 + jnp.asarray(_box_slack(grid), fdt) * u",
     "new": "x = x0 + 0 * u",
     "tests": (T + "test_rigorous_outer_maps_enclose_the_exact_box_of_a_steep_map[mode1]",)},
]
