# The evaluation protocol, in one place: train's final test, eval, predict and export read it.
protocol:
  max_disp: 192 # metrics count the pixels with valid & gt < max_disp (SceneFlow's protocol)
  pad_multiple: 32 # test-time inputs are padded (replicate, top and right) to this multiple
