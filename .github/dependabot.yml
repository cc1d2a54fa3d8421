# The workflows' actions, kept at their current major versions. One pull request for all of them: the artifact
# actions must move together (the publish job downloads what the build jobs uploaded).
version: 2
updates:
  - package-ecosystem: github-actions
    directory: /
    schedule:
      interval: weekly
    groups:
      actions:
        patterns: ["*"]
