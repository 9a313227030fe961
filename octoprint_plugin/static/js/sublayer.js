/*
 * Sublayer tab: processing progress (plugin messages), pairing a G-code with a mesh,
 * recent results, and the daemon's status read through the plugin's API.
 */
$(function () {
    function SublayerViewModel(parameters) {
        var self = this;
        self.loginState = parameters[0];
        self.settings = parameters[1];

        self.mode = ko.observable("upload");
        self.progress = ko.observable({});
        self.results = ko.observableArray([]);
        self.daemon = ko.observable(null);
        self.daemonLine = ko.observable("");
        self.dashboard = ko.observable("");
        self.showDashboard = ko.observable(false);
        self.gcodes = ko.observableArray([]);
        self.meshes = ko.observableArray([]);
        self.pairGcode = ko.observable();
        self.pairMesh = ko.observable();
        self.active = ko.pureComputed(function () {
            var p = self.progress();
            return Object.keys(p).map(function (k) { return {path: k, progress: p[k]}; });
        });

        self.describe = function (r) {
            if (r.type === "error") return r.message;
            var s = r.stats || {};
            var parts = [r.path];
            if (s.vertices_displaced !== undefined) parts.push(s.vertices_displaced + " vertices moved");
            if (s.time_change_pct !== undefined) parts.push((s.time_change_pct >= 0 ? "+" : "") + s.time_change_pct.toFixed(1) + "% time");
            return parts.join(", ");
        };

        self.daemonField = function (dotted) {
            var v = self.daemon();
            dotted.split(".").forEach(function (k) { v = (v === null || v === undefined) ? v : v[k]; });
            return (v === null || v === undefined) ? "–" : String(v);
        };
        self.daemonJob = ko.pureComputed(function () {
            var d = self.daemon();
            if (!d || !d.job) return "–";
            if (!d.job.active) return "idle";
            var layer = d.job.layer !== null && d.job.layer !== undefined ? d.job.layer : "?";
            var total = d.job.layers_total ? " / " + d.job.layers_total : "";
            return (d.job.paused ? "paused, " : "printing, ") + "layer " + layer + total;
        });

        self.toggleDashboard = function () { self.showDashboard(!self.showDashboard()); };

        self.applyStatus = function (data) {
            self.mode(data.mode);
            self.progress(data.progress || {});
            self.results((data.results || []).slice().reverse());
            self.dashboard(data.dashboard || "");
            var d = data.daemon || {};
            self.daemon(d.status || null);
            self.daemonLine(d.reachable === false ? d.error : (d.reachable ? "" : "…"));
        };

        self.poll = function () {
            if (!self.loginState.isUser()) return;
            OctoPrint.simpleApiGet("sublayer").done(self.applyStatus);
        };

        self.refreshFiles = function () {
            OctoPrint.files.list(true).done(function (response) {
                var gcodes = [], meshes = [];
                var walk = function (entries) {
                    entries.forEach(function (e) {
                        if (e.type === "folder") walk(e.children || []);
                        else if (e.type === "machinecode") gcodes.push(e.path);
                        else if (e.type === "model") meshes.push(e.path);
                    });
                };
                walk(response.files || []);
                self.gcodes(gcodes.sort());
                self.meshes(meshes.sort());
            });
        };

        self.pairAndProcess = function () {
            OctoPrint.simpleApiCommand("sublayer", "process", {path: self.pairGcode(), mesh: self.pairMesh()})
                .fail(function (xhr) {
                    new PNotify({title: "Sublayer", text: (xhr.responseJSON && xhr.responseJSON.error) || xhr.statusText, type: "error"});
                });
        };

        self.onDataUpdaterPluginMessage = function (plugin, data) {
            if (plugin !== "sublayer") return;
            var p = Object.assign({}, self.progress());
            if (data.type === "queued" || data.type === "progress") {
                p[data.path] = data.progress || 0;
                self.progress(p);
            } else if (data.type === "done") {
                delete p[data.source];
                self.progress(p);
                self.results.unshift(data);
                new PNotify({title: "Sublayer", text: "Anti-aliased " + data.source + " → " + data.path, type: "success"});
            } else if (data.type === "error") {
                if (data.path) { delete p[data.path]; self.progress(p); }
                self.results.unshift(data);
                new PNotify({title: "Sublayer", text: data.message, type: "error", hide: false});
            } else if (data.type === "waiting") {
                new PNotify({title: "Sublayer", text: "No mesh for " + data.path + " yet: upload it with the same name, or pair it in the Sublayer tab", type: "info"});
            } else if (data.type === "live") {
                new PNotify({title: "Sublayer", text: data.mesh ? "Daemon anti-aliases " + data.path + " with " + data.mesh : "Daemon passes " + data.path + " through unmodified", type: "info"});
            }
        };

        self.onStartupComplete = function () {
            self.poll();
            self.refreshFiles();
            self.timer = setInterval(self.poll, 2000);
        };
        self.onEventUpdatedFiles = self.refreshFiles;
    }

    OCTOPRINT_VIEWMODELS.push({
        construct: SublayerViewModel,
        dependencies: ["loginStateViewModel", "settingsViewModel"],
        elements: ["#sublayer_tab"]
    });
});
