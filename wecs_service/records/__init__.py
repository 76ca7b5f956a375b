"""After the run: reading a record back and writing it for other tools.

- :mod:`~wecs_service.records.reader`: :func:`load_record` (whole lines only, rotated
  parts, where a cut record stopped);
- :mod:`~wecs_service.records.messages` (pure): a record as timed messages on channels
  with JSON Schemas (CAN decoded by the DBC);
- :mod:`~wecs_service.records.writers`: MCAP (the ``mcap`` library) and CSV;
- ``export_cli`` (``wecs-export``). See ``docs/recording.md``, "After the run".
"""
