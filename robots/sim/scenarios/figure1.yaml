# The paper's Figure 1 as a scenario: two robots on parallel corridors, one helper that can
# localize one of them once, at its waypoint w3 (step 45 of both plans), and one landmark on
# the obstacle beside robot 1's corridor (figure1_landmarks.yaml). Run it with and without
# `--landmarks`; `voa reproduce` reports what the exact model decides in both settings.
map: example:figure1
robots:
  - id: r1
    waypoints: [[10, 30], [25, 30], [40, 30], [55, 30], [70, 30], [85, 30]]
    noise: {delta_sigma: 0.2}
  - id: r2
    waypoints: [[10, 10], [25, 10], [40, 10], [55, 10], [70, 10], [85, 10]]
    noise: {delta_sigma: 0.2}
