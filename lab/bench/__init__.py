"""The benchmarks behind BENCHMARKS.md, one module (or package) per part measured."""
