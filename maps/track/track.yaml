image: track.png
resolution: 0.05
origin:
- -47.39859317102744
- -27.39859317102744
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
