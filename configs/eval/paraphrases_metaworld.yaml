# Paraphrases of the MetaWorld tasks of the committed datasets (tests/fixtures/datasets/mw-*),
# mildest first: severity s uses entry s (the last one when there are fewer).
# Format: `task string: [paraphrase, ...]`; every task of the evaluated episodes must be listed.
"reach the goal position with the gripper":
  - "move the gripper to the goal position"
  - "bring the gripper to the target"
  - "go to the goal"
  - "reach the target spot"
  - "position the end effector over the marked location"
"push the puck to the goal":
  - "push the puck towards the goal"
  - "slide the puck to the target"
  - "move the puck to the goal region"
  - "shove the disc to the marked spot"
  - "get the hockey puck onto the target by pushing it"
"pick up the puck and place it at the goal":
  - "pick the puck up and put it at the goal"
  - "grasp the puck and move it to the target"
  - "lift the puck and set it down at the goal"
  - "grab the disc and drop it on the target"
  - "take the hockey puck and deliver it to the marked location"
