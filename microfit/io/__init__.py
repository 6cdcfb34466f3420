"""Files in and out, one module per format or concern.

``atomic`` (the one writer of every output file), ``atomic_set`` (several files as one),
``folder_swap`` (a folder replaced whole), ``atomic_rename`` (the step those three share),
``inputs`` (regular input files only), ``csv_schema`` / ``csv_reader`` / ``csv_writer`` (the
measurement CSV), ``merl`` (MERL ``.binary``), ``fit_json`` (the fit document and its JSON
Schema), ``maps_json`` (a maps folder's ``maps.json``), ``strict_json`` (the untrusting JSON
reader both share), ``exr`` (the albedo table as OpenEXR).
"""
