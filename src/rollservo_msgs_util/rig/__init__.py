"""The rig's launcher: command line (`launcher`, ``rollservo-rig``), plant and controller
processes with the bag recorder (`rig`), the launcher's monitor node (`monitor`), the
recorder process (`recorder_process`) and the judgement of a run (`health`). The nodes are
started as processes (``python -m rollservo_plant``), never imported.
"""
