# Secure profile of an agent: layer it over config/agent.yaml,
#   automerge_agent --ros-args -r __ns:=/robot1 --params-file config/agent.yaml \
#       --params-file config/secure/agent.yaml -p auth.keys_file:=/etc/automerge/keys.yaml
# Every descriptor is signed with this agent's key (HMAC-SHA256); a robot needs
# only its own entry of the keys file.
/**/automerge_agent:
  ros__parameters:
    auth:
      keys_file: /etc/automerge/keys.yaml
