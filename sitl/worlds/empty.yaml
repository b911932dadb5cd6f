# Nothing but the ground: the tracking baseline.
name: empty
description: no obstacles
obstacles: []
