"""Tests of the wire: message models, codecs, keys, the Arduino link and SCIP frames."""
