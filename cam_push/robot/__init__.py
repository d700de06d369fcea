"""The robot: the TORO humanoid's MJCF and the names the controller and the simulation use.

* ``toro``: the packaged TORO model (27 actuated DoF + free-floating pelvis), its joint groups,
  sites, sole geometry and keyframes (paper Sec. IV).
* ``build``: builds the packaged MJCF, ``cam_push/robot/assets/toro.xml``, from the TORO
  parameter table, with every modelling decision in the XML's header.
"""
