"""Reference implementations the toolkit is benchmarked against (see docs/performance.md)."""
