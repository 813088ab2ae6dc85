"""``python -m csisynth.bench``: the benchmark (``make bench``)."""

from csisynth.bench.bench import main

main()
