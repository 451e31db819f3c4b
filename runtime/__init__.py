"""The onboard runtime: the companion-computer daemon that flies a shielded ONNX policy over MAVLink.

- :mod:`aquashield.runtime.daemon`: ``aquashield run``, the MAVLink loop, health and failsafe.
- :mod:`aquashield.runtime.control`: one control step (leg brake, policy, shield, motor command).
- :mod:`aquashield.runtime.policy`: the ONNX policy through onnxruntime, its contract checked.
- :mod:`aquashield.runtime.guard`: the shield index's check of each action.
- :mod:`aquashield.runtime.estimator`: the extended Kalman filter and the observation's uncertainty box.
- :mod:`aquashield.runtime.link`: the daemon's side of the MAVLink link.

It imports the floor (:mod:`aquashield.core`), numpy, onnxruntime and pymavlink, nothing else.
"""
