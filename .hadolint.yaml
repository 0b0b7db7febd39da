# DL3008/DL3013: the image installs Debian's current packages and the project itself from the
# build context; pinning apt versions breaks on every Debian point release.
ignored:
  - DL3008
  - DL3013
