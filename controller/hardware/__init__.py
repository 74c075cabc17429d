"""Hardware behind small interfaces, each with a simulated twin that ships in the package.

:mod:`controller.hardware.motor` is the port the rest of the controller talks to the
motors through (the :class:`~controller.hardware.motor.Motor` protocol and the one
exchange); :mod:`controller.hardware.motor_models` holds each motor model's table;
:mod:`controller.hardware.ak80_9` speaks the CubeMars MIT-mode CAN protocol;
:mod:`controller.sim.sim_motor` answers the same frames, so the controller runs the
same driver code against the simulated exoskeleton and the real one.
:mod:`controller.hardware.sensors` holds the foot sensors' frames,
:mod:`controller.hardware.bus_faults` the ways a CAN bus fails, and
:mod:`controller.hardware.bringup` the bring-up steps of a lab (open the bus, check the
motors, zero the encoders, check each motor's direction). Nothing here imports the
simulated patient, so ``device = "can"`` loads none of it.
"""
