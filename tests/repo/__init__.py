"""Tests of rules over the whole tree: layers, keys, errors, lint, Dockerfiles, deploy files, the suite itself."""
