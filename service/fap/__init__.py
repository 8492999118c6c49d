"""MPEG-4 face animation: FAPs, FAPU, the FBA bitstream, FAP files and a CANDIDE-3 player.

Modules: ``faps`` (the 68 FAPs), ``fapu`` (FAPU and FAPs from CANDIDE-3 vertices), ``arith``
and ``fba`` (the FBA predictive-mode codec), ``fapfile`` (ASCII ``.fap`` and JSON lines),
``player`` (FAPs -> animated CANDIDE-3 mesh -> images/video) and ``cli``
(``facetrack fba ...``). numpy, OpenCV and the standard library only.
"""
