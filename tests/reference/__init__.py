"""Independent float64 NumPy reference implementations used by the tests."""
