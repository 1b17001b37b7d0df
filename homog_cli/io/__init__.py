"""Everything that touches files, by job: ``files`` (atomic writes, output checks, capped reads),
``journal`` (appended logs, locks), ``images`` (headers, orientation, decoding; ``encoders``),
``video`` (frames in and out), ``geo``/``gdal``/``geotiff`` (georeferenced rasters), ``tables``
(correspondences, points, manifests) and ``results`` (JSON, homography files, presets, views,
batch records). No other part of homog opens, writes or deletes a file. This face hands on the
names callers use, importing each submodule when one of its names is first asked for (a command
that reads images does not import the CSV parser)."""

from __future__ import annotations

_NAMES = {
    "journal": ("AppendLog", "FolderLock"),
    "files": ("MAX_FILE_BYTES", "atomic_write_bytes", "atomic_write_text", "check_not_an_input", "check_output_dir",
              "check_output_file", "file_digest", "is_sink", "make_dir", "own_dir", "read_bytes", "read_stdin_text", "read_text", "remove_file", "tree_digest"),
    "geo": ("BLOCK", "GEO_SUFFIXES", "RasterInfo", "crs_matrix", "georeferenced_info", "looks_geo", "raster_info",
            "read_bands", "render"),
    "gdal": ("_rasterio_or_refuse", "geo_available", "gdal_errors", "in_thread"),
    "geotiff": ("GeoTiffWriter", "gcp_text", "write_geotiff"),
    "images": ("CHECKED_FORMATS", "PNG_COMPRESSION", "SUITE_PNG_COMPRESSION", "LoadedImage", "apply_orientation",
               "encode_image", "image_header", "load_image", "load_images", "ImageSequence", "quiet_opencv", "read_image",
               "write_image"),
    "results": ("RESULT_FORMATS", "check_result_path", "code_version", "format_homography", "load_results", "read_config",
                "read_homography", "read_json", "read_truth", "read_views", "to_json_text", "write_json", "write_result"),
    "video": ("VIDEO_SUFFIXES", "VideoReader", "VideoWriter", "is_video"),
    "tables": ("MANIFEST_COLUMNS", "MATCH_COLUMNS", "MATCH_FORMATS", "format_matches", "matches_array",
               "append_manifest", "parse_matches", "parse_table", "read_manifest", "read_matches", "read_points", "write_manifest",
               "write_matches"),
}
_WHERE = {name: module for module, names in _NAMES.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        import importlib

        value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
