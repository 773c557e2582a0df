"""The CPV wire protocol (issue 3); nothing here yet but the package."""
