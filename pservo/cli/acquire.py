"""Commands of this group; registered by pservo.cli.main."""

COMMANDS: list = []
