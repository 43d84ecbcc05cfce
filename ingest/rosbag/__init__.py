"""Robot recordings as ROS writes them: rosbag2 folders (MCAP or sqlite3 storage) and ROS 1
``.bag`` files. :mod:`ingest.rosbag.metadata` reads a rosbag2 folder's ``metadata.yaml``;
:mod:`ingest.rosbag.reader` reads ``.bag`` files and sqlite3 folders through the ``rosbags``
library. Both feed the one camera-log layer in :mod:`ingest.recording`."""
