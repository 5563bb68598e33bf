# Real logs at 10 Hz (the 2014 Erle ArduCopter 3.3 DataFlash flights, the CUAV 4.1 ones): everything else is
# the built-in default (docs/MODEL.md "Which is the default"; the default model, its extras and its training
# were measured on those flights: docs/RESULTS.md "Table 3 on a real vehicle"). What differs at 10 Hz is the
# delay embedding: the default delays 1 / 5 / 20 samples (history 61 = 2 s at 30 Hz) would span 6 s here
# and drop every airborne stretch shorter than that; [1, 2, 5] (history 16 = 1.5 s) won on the held-out
# Erle flights (13 / 12 of 18 paired runs over [1, 2, 7], 2026-12-19).
#
#   mdk-mav train flights/ -o vehicle.pt -c configs/real_10hz.yaml
model:
  taus: [1, 2, 5]           # history 16 samples (1.5 s at 10 Hz) instead of 61
