"""Deployment: ONNX export of the detectors' networks (:mod:`bench.deploy.export`) and the
runtimes that run them in the profile (:mod:`bench.deploy.runtimes`). See ``docs/deployment.md``."""
