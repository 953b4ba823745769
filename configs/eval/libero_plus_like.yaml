# A LIBERO-Plus-like offline perturbation suite for `robust-wam eval` (docs/eval.md).
# Every perturbation acts on the decoded camera frames (u8 RGB) before the policy's own resize
# and normalisation, or (paraphrase) on the instruction; its strength at level s is documented
# in docs/eval.md (`scale` multiplies it). An axis' error at a level is the mean over its
# perturbations. Add axes or entries freely; the object-layout, background-texture and
# robot-initial-state axes of LIBERO-Plus need a simulator and are not offline perturbations.
name: libero_plus_like
seed: 0
severities: [1, 2, 3, 4, 5]
axes:
  - name: lighting
    perturbations:
      - {kind: brightness}
      - {kind: brightness, scale: -1}
      - {kind: gamma}
      - {kind: color_temperature}
      - {kind: colored_light, color: purple}
      - {kind: colored_light, color: cyan}
  - name: camera
    perturbations:
      - {kind: shift}
      - {kind: rotate}
      - {kind: zoom}
  - name: sensor_noise
    perturbations:
      - {kind: gaussian_noise}
      - {kind: salt_and_pepper}
      - {kind: blur}
      - {kind: jpeg}
  - name: color
    perturbations:
      - {kind: hue}
      - {kind: saturation}
  - name: language
    perturbations:
      - {kind: paraphrase, file: paraphrases_metaworld.yaml}
