"""The flight: the synchronous control step, its controllers and reference, and the async loops around them."""
