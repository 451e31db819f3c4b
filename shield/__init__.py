"""The verifier: sound output bounds of ONNX policies over input boxes, branch and bound over
sub-boxes, the violation metric, and the shield index it writes.

- :mod:`aquashield.shield.network`: the ONNX loader into the network IR; :mod:`aquashield.shield.ops`: one
  class per operator (evaluation, interval, symbolic and back-substitution rules).
- :mod:`aquashield.shield.bounds`: the bound sweeps over batches of boxes.
- :mod:`aquashield.shield.spec`: properties from VNN-LIB or decision-property files.
- :mod:`aquashield.shield.bab`: branch and bound over sub-boxes; :mod:`aquashield.shield.estimate`: the
  sampled violation in the undecided volume; :mod:`aquashield.shield.invariant`: recurrent state boxes.
- :mod:`aquashield.shield.verify`: ``aquashield verify``, the report and the index
  (the file format: :mod:`aquashield.core.index`).
"""
