"""Vehicle agent: one process per vehicle; proposes intents, executes approved plans, or drives alone (IA)."""
