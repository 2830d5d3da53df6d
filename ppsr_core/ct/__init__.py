"""CT images in: DICOM series reading, a synthetic phantom, marker detection, Slicer markups.

The CT frame is the DICOM patient frame (LPS), in metres (``docs/ct.md``).
"""
