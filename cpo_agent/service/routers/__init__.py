"""The agent's HTTP routes, one router per resource group: the dashboard, status, live state, records."""
