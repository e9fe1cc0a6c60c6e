"""Readers of published demonstration formats; importing this package registers them.

Sources: ``roboturk`` (robosuite / RoboTurk ``demo.hdf5`` + ``models/``), ``robomimic``,
``robosuite`` (tvirl's scripted-expert recordings, robomimic layout), ``mime`` (MIME Baxter
demos) and ``mocap`` (CMU ASF/AMC or BVH motion capture). See docs/datasets.md.
"""

from tvirl.data.readers import mime, mocap, robomimic, robosuite_hdf5

__all__ = ["mime", "mocap", "robomimic", "robosuite_hdf5"]
