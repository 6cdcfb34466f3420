"""Files in and out, one module per format or concern.

``atomic`` (the one writer of every output file), ``inputs`` (regular input files only),
``csv_schema`` / ``csv_reader`` / ``csv_writer`` (the measurement CSV), ``merl`` (MERL
``.binary``), ``fit_json`` (the fit document and its JSON Schema), ``exr`` (the albedo table
as OpenEXR).
"""
