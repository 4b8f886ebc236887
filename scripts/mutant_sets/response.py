"""Mutants of vibrojax/response.py: the escape that linear_response reports (the randomized-
parameter gradient's above all) and the randomized gradient's standard error."""

F = "vibrojax/response.py"
T = "tests/test_response.py::"
RANDOMIZED = T + "test_randomized_escape_and_gradient_of_a_constant_map_in_closed_form"

MUTANTS = [
    {"name": "response-randomized-escape-ghosts",
     "breaks": "the randomized gradient's escape normalised over all 3K points of a box "
               "(the two ghost images' zero weights included)",
     "file": F, "old": "escape=float(max(0.0, pi @ (1.0 - m_np / K))), smoothing",
     "new": "escape=float(max(0.0, pi @ (1.0 - m_np / (3 * K)))), smoothing",
     "tests": (RANDOMIZED,)},
    {"name": "response-randomized-escape-unweighted",
     "breaks": "the randomized gradient's escape averaged over the boxes, not under the "
               "stationary distribution",
     "file": F, "old": "escape=float(max(0.0, pi @ (1.0 - m_np / K))), smoothing",
     "new": "escape=float(max(0.0, np.mean(1.0 - m_np / K))), smoothing", "tests": (RANDOMIZED,)},
    {"name": "response-randomized-stderr-mean",
     "breaks": "the randomized gradient's standard error from the mean square of the terms, "
               "not their sum",
     "file": F, "old": "np.sqrt((terms ** 2).sum(axis=(0, 1)))",
     "new": "np.sqrt((terms ** 2).mean(axis=(0, 1)))", "tests": (RANDOMIZED,)},
    {"name": "response-escape-unweighted",
     "breaks": "linear_response's escape averaged over the boxes, not under pi",
     "file": F, "old": "escape = float(max(0.0, pi @ (1.0 - m_np / K)))",
     "new": "escape = float(max(0.0, np.mean(1.0 - m_np / K)))",
     "tests": (T + "test_escape_without_gradient_of_a_constant_map_in_closed_form",)},
]
