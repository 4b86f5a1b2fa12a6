"""Lab integration: the Lab Streaming Layer outlets (:mod:`armcapd.lab.lsl`, the optional extra ``lsl``)."""
