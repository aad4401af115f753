"""Writers of camera logs in every flavour pedlog reads, the message definitions they record, and a fuzzer.

For tests, the benchmark and the sample only.

Nothing on the product's own path imports this package (tests/test_layering.py holds it).
"""
