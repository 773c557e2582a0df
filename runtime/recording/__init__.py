"""Recording a run to MCAP, in ROS 2 message types (docs/recording.md).

The loop's side (``tap``) packs each cycle into a compact record and hands batches to a writer
process (``writer``) through a pipe, never waiting: the writer turns them into CDR messages
(``cdr``, ``schemas``) in an MCAP file.  ``reader`` reads a recording back for replay, reports
and ``gazeloop record``.
"""
